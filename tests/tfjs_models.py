"""Helpers that write small TF.js graph models (model.json + one weight shard) for the tests."""

import base64
import json

import numpy as np


def s_attr(text: str) -> dict:
    return {"s": base64.b64encode(text.encode()).decode()}


def ints_attr(values) -> dict:
    return {"list": {"i": [str(v) for v in values]}}


def write_model(folder, nodes, consts: dict, outputs: list[str], float16: bool = False):
    """model.json + one weight shard holding ``consts`` (float32, or float16-quantised)."""
    manifest, blobs = [], []
    for name, value in consts.items():
        value = np.asarray(value)
        entry = {"name": name, "shape": list(value.shape), "dtype": "int32" if value.dtype.kind == "i" else "float32"}
        if float16 and value.dtype.kind == "f":
            entry["quantization"] = {"dtype": "float16", "original_dtype": "float32"}
            blobs.append(value.astype(np.float16).tobytes())
        else:
            blobs.append(value.astype(np.int32 if value.dtype.kind == "i" else np.float32).tobytes())
        manifest.append(entry)
        nodes.append({"name": name, "op": "Const"})
    (folder / "group1-shard1of1.bin").write_bytes(b"".join(blobs))
    model = {"format": "graph-model", "modelTopology": {"node": nodes},
             "weightsManifest": [{"paths": ["group1-shard1of1.bin"], "weights": manifest}],
             "signature": {"outputs": {o: {"name": o} for o in outputs}}}
    path = folder / "model.json"
    path.write_text(json.dumps(model))
    return path


def fixed_output_model(folder, y: np.ndarray):
    """A graph model (int32 image in) whose output is ``y`` whatever the image (it still reads it)."""
    nodes = [{"name": "input", "op": "Placeholder", "attr": {"dtype": {"type": "DT_INT32"}}},
             {"name": "asfloat", "op": "Cast", "input": ["input"], "attr": {"DstT": {"type": "DT_FLOAT"}}},
             {"name": "total", "op": "Sum", "input": ["asfloat", "axes"], "attr": {"keep_dims": {"b": False}}},
             {"name": "nothing", "op": "Mul", "input": ["total", "zero"]},
             {"name": "Identity", "op": "AddV2", "input": ["y", "nothing"]}]
    return write_model(folder, nodes, {"axes": np.array([0, 1, 2, 3], np.int32), "zero": np.array(0, np.float32),
                                        "y": y}, ["Identity:0"])
