"""Flow backends other than DIS: precomputed files (.npz, .flo folder) and their errors."""

import numpy as np
import pytest

from anthrotap.errors import InputError
from anthrotap.flow import FlowConfig, compute_flows
from anthrotap.flow.precomputed import read_flo, save_flow_npz, write_flo


def _video(T=3, H=24, W=32):
    return np.random.default_rng(0).integers(0, 255, (T, H, W, 3), dtype=np.uint8)


def _known_flows(T=3, H=24, W=32):
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    fwd = np.stack([np.stack([x * 0.1 + t, y * -0.05], -1) for t in range(T - 1)])
    bwd = -fwd + 0.25
    return fwd.astype(np.float32), bwd.astype(np.float32)


def test_flo_round_trip_is_exact_and_in_middlebury_layout(tmp_path):
    flow = _known_flows()[0][1]
    write_flo(tmp_path / "a.flo", flow)
    raw = (tmp_path / "a.flo").read_bytes()
    # Middlebury: float32 202021.25, int32 width, int32 height, then row-major (u, v) float32
    assert np.frombuffer(raw[:4], np.float32)[0] == 202021.25
    assert np.frombuffer(raw[4:12], np.int32).tolist() == [32, 24]
    assert np.frombuffer(raw[12:20], np.float32).tolist() == [flow[0, 0, 0], flow[0, 0, 1]]
    np.testing.assert_array_equal(read_flo(tmp_path / "a.flo"), flow)


def test_precomputed_npz_and_folder_give_the_stored_flows(tmp_path):
    fwd, bwd = _known_flows()
    save_flow_npz(tmp_path / "v.npz", fwd, bwd)
    folder = tmp_path / "flo"
    folder.mkdir()
    for t in range(len(fwd)):
        write_flo(folder / f"forward_{t:05d}.flo", fwd[t])
        write_flo(folder / f"backward_{t:05d}.flo", bwd[t])
    for path in (tmp_path / "v.npz", folder):
        f, b = compute_flows(_video(), FlowConfig(backend="precomputed", precomputed_path=path))
        np.testing.assert_array_equal(f, fwd)
        np.testing.assert_array_equal(b, bwd)


def test_precomputed_flow_for_half_size_frames_is_resized_and_scaled(tmp_path):
    H, W = 24, 32
    # a constant flow of (1.5, -0.5) px at half size is (3, -1) px at full size
    half = np.broadcast_to(np.float32([1.5, -0.5]), (2, H // 2, W // 2, 2)).copy()
    save_flow_npz(tmp_path / "half.npz", half, -half)
    f, b = compute_flows(_video(3, H, W), FlowConfig(backend="precomputed", precomputed_path=tmp_path / "half.npz"))
    assert f.shape == (2, H, W, 2)
    np.testing.assert_allclose(f, np.broadcast_to(np.float32([3.0, -1.0]), f.shape), atol=1e-5)
    np.testing.assert_allclose(b, -f, atol=1e-5)


@pytest.mark.parametrize("case, message", [
    ("pairs", "2 pairs for a video of 4 frames"), ("nan", "NaN or inf"), ("aspect", "aspect differs"),
    ("missing", "missing array 'backward'"), ("not_npz", "not a readable .npz"), ("gap", "without gaps"),
    ("absent", "not found"), ("truncated", "truncated .flo"),
])
def test_bad_precomputed_flow_names_the_file_and_the_problem(tmp_path, case, message):
    fwd, bwd = _known_flows()
    path = tmp_path / "f.npz"
    T = 3
    if case == "pairs":
        save_flow_npz(path, fwd, bwd)
        T = 4
    elif case == "nan":
        fwd[1, 3, 4, 0] = np.nan
        save_flow_npz(path, fwd, bwd)
    elif case == "aspect":
        save_flow_npz(path, fwd[:, :, :16], bwd[:, :, :16])
    elif case == "missing":
        np.savez(path, forward=fwd)
    elif case == "not_npz":
        path.write_bytes(b"garbage")
    elif case in ("gap", "truncated"):
        path = tmp_path / "flo"
        path.mkdir()
        write_flo(path / "forward_00000.flo", fwd[0])
        write_flo(path / "backward_00000.flo", bwd[0])
        if case == "gap":
            write_flo(path / "forward_00002.flo", fwd[0])
            write_flo(path / "backward_00002.flo", bwd[0])
        else:
            write_flo(path / "forward_00001.flo", fwd[1])
            write_flo(path / "backward_00001.flo", bwd[1])
            raw = (path / "backward_00001.flo").read_bytes()
            (path / "backward_00001.flo").write_bytes(raw[:100])
    elif case == "absent":
        path = tmp_path / "nothing.npz"
    with pytest.raises(InputError, match=message) as err:
        compute_flows(_video(T), FlowConfig(backend="precomputed", precomputed_path=path))
    assert str(path) in str(err.value) or case == "truncated"


@pytest.fixture(scope="module")
def raft_weights(tmp_path_factory):
    """A raft_large state dict made here (random weights: no weights ship or download)."""
    import torch

    from anthrotap.flow.raft import raft_large

    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("raft") / "raft_large.pth"
    torch.save(raft_large().state_dict(), path)
    return path


def test_raft_backend_loads_user_weights_and_runs_both_directions(raft_weights):
    import torch

    from anthrotap.flow.raft import load_raft, raft_pair

    video = np.random.default_rng(2).integers(0, 255, (3, 130, 138, 3), dtype=np.uint8)  # padded to 136x144 inside
    config = FlowConfig(backend="raft", raft_weights=raft_weights, raft_iterations=2)
    fwd, bwd = compute_flows(video, config)
    assert fwd.shape == bwd.shape == (2, 130, 138, 2) and fwd.dtype == np.float32 and np.isfinite(fwd).all()
    assert np.abs(fwd).max() > 0 and not np.allclose(fwd, bwd)  # random weights: some flow, direction matters
    # the loaded model is the saved one: same weights, and pair t's backward flow is the flow of (t+1, t)
    model = load_raft(raft_weights)
    saved = torch.load(raft_weights, weights_only=True)
    assert all(torch.equal(saved[k], v) for k, v in model.state_dict().items())
    back_of_swapped, _ = raft_pair(model, video[2], video[1], 2)
    np.testing.assert_allclose(back_of_swapped, bwd[1], atol=1e-4)
    again, _ = compute_flows(video, config)
    np.testing.assert_array_equal(again, fwd)


def test_raft_backend_errors_name_the_weights_file(raft_weights, tmp_path):
    import torch

    video = np.zeros((2, 128, 128, 3), np.uint8)
    with pytest.raises(InputError, match="needs raft_weights"):
        compute_flows(video, FlowConfig(backend="raft"))
    bad = tmp_path / "other.pth"
    torch.save({"conv.weight": torch.zeros(3)}, bad)
    with pytest.raises(InputError, match=f"{bad}: not raft_large weights"):
        compute_flows(video, FlowConfig(backend="raft", raft_weights=bad))
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not torch")
    with pytest.raises(InputError, match=f"{junk}: not a torch state dict"):
        compute_flows(video, FlowConfig(backend="raft", raft_weights=junk))
    with pytest.raises(InputError, match="at least 128x128"):
        compute_flows(np.zeros((2, 64, 64, 3), np.uint8), FlowConfig(backend="raft", raft_weights=raft_weights))
