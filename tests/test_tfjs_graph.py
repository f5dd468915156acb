"""The TF.js graph-model runner on graph models the tests write (weights made here), each op
checked against a direct definition written out in loops or another library (OpenCV's resize)."""

import cv2
import numpy as np
import pytest

from anthrotap.errors import InputError
from anthrotap.mesh.tfjs_graph import load_graph_model
from tfjs_models import ints_attr as _ints
from tfjs_models import s_attr as _s
from tfjs_models import write_model as _write_model


def _conv_reference(x, w, stride, depthwise=False):
    """TensorFlow's SAME convolution written out: output size ceil(in / stride), the odd pixel of
    padding after. x : (H, W, C); w : (k, k, C, O) or depthwise (k, k, C, 1)."""
    H, W, C = x.shape
    k = w.shape[0]
    out_h, out_w = -(-H // stride), -(-W // stride)
    pad_h = max((out_h - 1) * stride + k - H, 0)
    pad_w = max((out_w - 1) * stride + k - W, 0)
    xp = np.zeros((H + pad_h, W + pad_w, C), np.float64)
    xp[pad_h // 2: pad_h // 2 + H, pad_w // 2: pad_w // 2 + W] = x
    O = C if depthwise else w.shape[3]
    y = np.zeros((out_h, out_w, O))
    for i in range(out_h):
        for j in range(out_w):
            patch = xp[i * stride: i * stride + k, j * stride: j * stride + k]  # (k, k, C)
            if depthwise:
                y[i, j] = (patch * w[..., 0]).sum((0, 1))
            else:
                y[i, j] = np.einsum("abc,abco->o", patch, w)
    return y


def test_convolutions_resize_and_pooling_follow_tensorflow(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 8, 10, 3)).astype(np.float32)  # even sizes at stride 2: one pixel of padding, after
    w1 = rng.normal(size=(3, 3, 3, 4)).astype(np.float32)
    b1 = rng.normal(size=4).astype(np.float32)
    w2 = rng.normal(size=(3, 3, 4, 1)).astype(np.float32)
    nodes = [
        {"name": "input", "op": "Placeholder", "attr": {"dtype": {"type": "DT_FLOAT"}}},
        {"name": "conv", "op": "_FusedConv2D", "input": ["input", "w1", "b1"],
         "attr": {"strides": _ints([1, 2, 2, 1]), "padding": _s("SAME"), "data_format": _s("NHWC"),
                  "fused_ops": {"list": {"s": [_s("BiasAdd")["s"], _s("Relu6")["s"]]}}, "num_args": {"i": "1"}}},
        {"name": "dw", "op": "DepthwiseConv2dNative", "input": ["conv", "w2"],
         "attr": {"strides": _ints([1, 1, 1, 1]), "padding": _s("SAME"), "data_format": _s("NHWC")}},
        {"name": "up", "op": "ResizeBilinear", "input": ["dw", "size"],
         "attr": {"align_corners": {"b": False}, "half_pixel_centers": {"b": True}}},
        {"name": "pool", "op": "MaxPool", "input": ["up"],
         "attr": {"ksize": _ints([1, 3, 3, 1]), "strides": _ints([1, 1, 1, 1]), "padding": _s("SAME"),
                  "data_format": _s("NHWC")}},
    ]
    path = _write_model(tmp_path, nodes, {"w1": w1, "b1": b1, "w2": w2, "size": np.array([11, 13], np.int32)},
                        ["conv", "dw", "up", "pool"])
    out = load_graph_model(path).run({"input": x})

    conv = np.clip(_conv_reference(x[0], w1, 2) + b1, 0, 6)
    assert out["conv"].shape == (1, 4, 5, 4)
    np.testing.assert_allclose(out["conv"][0], conv, atol=1e-4)
    dw = _conv_reference(conv, w2, 1, depthwise=True)
    np.testing.assert_allclose(out["dw"][0], dw, atol=1e-4)
    # OpenCV's bilinear resize samples at half-pixel centres, as TensorFlow's does here
    up = np.stack([cv2.resize(dw[..., c].astype(np.float32), (13, 11), interpolation=cv2.INTER_LINEAR)
                   for c in range(4)], -1)
    np.testing.assert_allclose(out["up"][0], up, atol=1e-4)
    # the pooling alone, on the runner's own resize output: SAME pads with -inf
    padded = np.pad(out["up"][0], ((1, 1), (1, 1), (0, 0)), constant_values=-np.inf)
    pool = np.max([padded[i:i + 11, j:j + 13] for i in range(3) for j in range(3)], axis=0)
    np.testing.assert_allclose(out["pool"][0], pool, atol=1e-6)


def test_top_k_gather_and_slicing_follow_tensorflow(tmp_path):
    scores = np.array([[0.1, 0.9, 0.3], [0.7, 0.2, 0.8]], np.float32)
    nodes = [
        {"name": "input", "op": "Placeholder", "attr": {"dtype": {"type": "DT_FLOAT"}}},
        {"name": "flat", "op": "Reshape", "input": ["input", "shape"]},
        {"name": "top", "op": "TopKV2", "input": ["flat", "k"], "attr": {"sorted": {"b": True}}},
        {"name": "row", "op": "FloorDiv", "input": ["top:1", "three"]},
        {"name": "col", "op": "FloorMod", "input": ["top:1", "three"]},
        {"name": "idx", "op": "Pack", "input": ["row", "col"], "attr": {"axis": {"i": "1"}}},
        {"name": "picked", "op": "GatherNd", "input": ["input", "idx"]},
        {"name": "last", "op": "StridedSlice", "input": ["input", "b", "e", "st"],
         "attr": {"shrink_axis_mask": {"i": "2"}, "begin_mask": {"i": "1"}, "end_mask": {"i": "1"}}},
    ]
    path = _write_model(tmp_path, nodes, {"shape": np.array([-1], np.int32), "k": np.array(3, np.int32),
                                          "three": np.array(3, np.int32), "b": np.array([0, -1], np.int32),
                                          "e": np.array([0, 0], np.int32), "st": np.array([1, 1], np.int32)},
                        ["top:0", "top:1", "picked", "last"], float16=True)
    out = load_graph_model(path).run({"input": scores})
    np.testing.assert_array_equal(out["top:1"], [1, 5, 3])  # 0.9, 0.8, 0.7 in order
    np.testing.assert_allclose(out["top:0"], [0.9, 0.8, 0.7], rtol=1e-6)
    np.testing.assert_allclose(out["picked"], [0.9, 0.8, 0.7], rtol=1e-6)
    np.testing.assert_allclose(out["last"], [0.3, 0.8], rtol=1e-6)  # x[:, -1]


def test_float16_weights_are_expanded_as_tfjs_does(tmp_path):
    w = np.array([[[[0.1, -2.5]]]], np.float32)  # (1, 1, 1, 2): a 1x1 convolution
    nodes = [{"name": "input", "op": "Placeholder", "attr": {"dtype": {"type": "DT_FLOAT"}}},
             {"name": "conv", "op": "Conv2D", "input": ["input", "w"],
              "attr": {"strides": _ints([1, 1, 1, 1]), "padding": _s("VALID"), "data_format": _s("NHWC")}}]
    path = _write_model(tmp_path, nodes, {"w": w}, ["conv"], float16=True)
    out = load_graph_model(path).run({"input": np.ones((1, 2, 2, 1), np.float32)})["conv"]
    np.testing.assert_array_equal(out[0, 0, 0], w.astype(np.float16).astype(np.float32)[0, 0, 0])


def test_bad_models_name_the_file_and_the_problem(tmp_path):
    nodes = [{"name": "input", "op": "Placeholder"}, {"name": "odd", "op": "NonMaxSuppressionV5", "input": ["input"]}]
    path = _write_model(tmp_path, nodes, {}, ["odd"])
    with pytest.raises(InputError, match=r"model\.json: op NonMaxSuppressionV5"):
        load_graph_model(path)
    nodes = [{"name": "input", "op": "Placeholder"}, {"name": "sum", "op": "AddV2", "input": ["input", "c"]}]
    path = _write_model(tmp_path, nodes, {"c": np.ones(3, np.float32)}, ["sum"])
    (tmp_path / "group1-shard1of1.bin").unlink()
    with pytest.raises(InputError, match=r"model\.json: weight file missing"):
        load_graph_model(path)
    (tmp_path / "model.json").write_text("{}")
    with pytest.raises(InputError, match=r"model\.json: not a TF\.js graph model"):
        load_graph_model(tmp_path / "model.json")
