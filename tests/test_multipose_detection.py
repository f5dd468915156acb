"""``DetectionConfig.multipose_model_path``: MoveNet MultiPose's people join the LiteRT pass's
detections where BlazePose found nobody there, with their 17 COCO keypoints only. The MoveNet
model here is one the test writes (its output fixed, laid out as MoveNet's): one person on the
real clip's walker, whom BlazePose finds, and one where nobody is."""

import numpy as np
import pytest

from anthrotap.mesh.detect import DetectionConfig, detect_people
from anthrotap.mesh.landmarks import BLAZEPOSE_TO_COCO
from anthrotap.video import DecodeConfig, read_frames

from tfjs_models import fixed_output_model


@pytest.fixture(scope="module")
def clip(sample_video):
    frames, fps = read_frames(sample_video, DecodeConfig(max_side=1280, max_frames=68))
    return frames[60:68], fps  # the walking person is in view; 1280 px wide: detection works at 640 (k = 2)


def _person(xy_norm: np.ndarray, score: float) -> np.ndarray:
    """One row of MoveNet MultiPose's output: 17 x (y, x, score), box (ymin, xmin, ymax, xmax), score."""
    row = np.zeros(56, np.float32)
    row[:51] = np.concatenate([xy_norm[:, ::-1], np.full((17, 1), 0.9)], 1).reshape(-1)
    row[51:55] = [xy_norm[:, 1].min(), xy_norm[:, 0].min(), xy_norm[:, 1].max(), xy_norm[:, 0].max()]
    row[55] = score
    return row


def test_multipose_people_join_where_blazepose_found_nobody(clip, tmp_path):
    frames, fps = clip
    T, H, W = frames.shape[:3]
    plain = detect_people(frames, fps, DetectionConfig())
    t0 = int(np.argmax(plain.count >= 1))
    walker = plain.keypoints[t0, 0][BLAZEPOSE_TO_COCO]  # (17, 2) frame px
    # the same walker as MoveNet would report him (working frame = half size), and a newcomer in
    # the top-left corner where nobody is
    stranger = np.stack([np.linspace(0.02, 0.06, 17), np.linspace(0.05, 0.25, 17)], 1)
    y = np.zeros((1, 6, 56), np.float32)
    y[0, 0] = _person(((walker + 0.5) / 2 - 0.5) / [W / 2, H / 2], 0.8)
    y[0, 1] = _person(stranger, 0.7)
    y[0, 2] = _person(stranger, 0.05)  # below multipose_min_score
    model = fixed_output_model(tmp_path, y)
    det = detect_people(frames, fps, DetectionConfig(multipose_model_path=model))
    assert (det.count == plain.count + 1).all(), (plain.count, det.count)  # the walker is not counted twice
    for t in range(T):
        new = int(plain.count[t])  # BlazePose's people first, then MoveNet's
        np.testing.assert_array_equal(det.keypoints[t, :new], plain.keypoints[t, :new])
        # working pixel p lies at frame pixel (p + 0.5) * 2 - 0.5
        expected = (stranger * [W / 2, H / 2] + 0.5) * 2 - 0.5
        np.testing.assert_allclose(det.keypoints[t, new][BLAZEPOSE_TO_COCO], expected, atol=1e-3)
        assert np.allclose(det.confidence[t, new][BLAZEPOSE_TO_COCO], 0.9)
        others = np.setdiff1d(np.arange(33), BLAZEPOSE_TO_COCO)
        assert (det.confidence[t, new][others] == 0).all() and np.isnan(det.keypoints[t, new][others]).all()
        assert np.isnan(det.world[t, new]).all()  # 2D keypoints only


def test_every_nth_frame_and_bad_models(clip, tmp_path):
    frames, fps = clip
    y = np.zeros((1, 6, 56), np.float32)
    y[0, 0] = _person(np.stack([np.linspace(0.02, 0.06, 17), np.linspace(0.05, 0.25, 17)], 1), 0.7)
    model = fixed_output_model(tmp_path, y)
    plain = detect_people(frames[:4], fps, DetectionConfig())
    det = detect_people(frames[:4], fps, DetectionConfig(multipose_model_path=model, multipose_every=2))
    assert (det.count - plain.count).tolist() == [1, 0, 1, 0]
    with pytest.raises(ValueError, match="LiteRT runtime only"):
        DetectionConfig(multipose_model_path=model, runtime="mediapipe")
    (tmp_path / "bad.json").write_text("{}")
    from anthrotap.errors import InputError

    with pytest.raises(InputError, match=r"bad\.json: not a TF\.js graph model"):
        detect_people(frames[:1], fps, DetectionConfig(multipose_model_path=tmp_path / "bad.json"))
