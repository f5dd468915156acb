import cv2
import numpy as np
import pytest

from anthrotap.flow import FlowConfig, compute_flows


def shifted_pair(dx, dy, H=120, W=160, seed=0):
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.integers(0, 255, (H + 40, W + 40, 3), dtype=np.uint8), (7, 7), 0)
    first = big[20:20 + H, 20:20 + W]
    second = big[20 - dy:20 - dy + H, 20 - dx:20 - dx + W]  # content moves by (+dx, +dy)
    return np.stack([first, second])


@pytest.mark.parametrize("preset", ["fast", "medium"])
def test_recovers_translation(preset):
    fwd, bwd = compute_flows(shifted_pair(3, -2), FlowConfig(preset=preset))
    assert fwd.shape == (1, 120, 160, 2) and fwd.dtype == np.float32
    inner = (slice(None), slice(20, -20), slice(20, -20))
    np.testing.assert_allclose(np.median(fwd[inner].reshape(-1, 2), axis=0), [3, -2], atol=0.3)
    np.testing.assert_allclose(np.median(bwd[inner].reshape(-1, 2), axis=0), [-3, 2], atol=0.3)


def test_pairs_count_and_gray_input():
    video = np.concatenate([shifted_pair(1, 0), shifted_pair(1, 0)[1:]])
    fwd, bwd = compute_flows(video[..., 0])
    assert fwd.shape[0] == bwd.shape[0] == 2


def test_rejects_float_frames():
    with pytest.raises(ValueError, match="uint8"):
        compute_flows(np.zeros((2, 8, 8, 3), np.float32))


def test_stored_flow_is_quantised_to_a_64th_of_a_pixel():
    from anthrotap.flow import FLOW_STORAGE_STEP, quantise_flow

    flow = np.random.default_rng(0).uniform(-30, 30, (4, 8, 8, 2)).astype(np.float32)
    q = quantise_flow(flow)
    assert q.dtype == np.float16
    assert np.abs(q.astype(np.float32) - flow).max() <= FLOW_STORAGE_STEP / 2 + 1e-6
    np.testing.assert_array_equal(q.astype(np.float32) * 64, np.round(q.astype(np.float32) * 64))


def test_quantised_flows_are_the_float32_flows_on_a_64th_pixel_grid():
    from anthrotap.flow import compute_flows

    rng = np.random.default_rng(1)
    base = (rng.uniform(0, 255, (40, 60))).astype(np.uint8)
    frames = np.stack([np.roll(base, s, axis=1) for s in range(3)])
    f32 = compute_flows(frames)
    f16 = compute_flows(frames, quantised=True)
    for a, b in zip(f32, f16):
        assert b.dtype == np.float16 and b.shape == a.shape
        b = b.astype(np.float64)
        assert np.abs(b - a).max() <= 1 / 128 + 1e-6  # half a grid step
        assert (b * 64 == np.round(b * 64)).all()  # on the grid
    # a 2 px shift to the right is found as +2 px in x (DIS on a textured image), a check of the values
    assert abs(float(np.median(f16[0][1][5:-5, 5:-5, 0])) - 1.0) < 0.25
