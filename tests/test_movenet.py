"""MoveNet MultiPose's output layout read into frame pixels, on a graph model the test writes: its
output is a fixed (1, 6, 56) tensor laid out as MoveNet's model card gives it (17 x (y, x, score),
then ymin, xmin, ymax, xmax, score; all normalised)."""

import numpy as np
import pytest

from anthrotap.errors import InputError
from anthrotap.mesh.movenet import MoveNetMultiPose

from tfjs_models import fixed_output_model as _fixed_output_model


def test_people_come_back_in_frame_pixels_and_low_scores_are_dropped(tmp_path):
    y = np.zeros((1, 6, 56), np.float32)
    y[0, 0, 0:3] = [0.25, 0.5, 0.9]  # nose at y = 0.25, x = 0.5 of the frame, score 0.9
    y[0, 0, 48:51] = [0.75, 0.125, 0.4]  # right ankle
    y[0, 0, 51:56] = [0.1, 0.2, 0.9, 0.6, 0.8]  # box ymin xmin ymax xmax, score
    y[0, 1, 55] = 0.05  # below min_score
    net = MoveNetMultiPose(_fixed_output_model(tmp_path, y))
    frame = np.zeros((100, 200, 3), np.uint8)
    res = net.detect(frame, scale=1.0, min_score=0.1)
    assert res.keypoints.shape == (1, 17, 2) and res.score.tolist() == pytest.approx([0.8])
    np.testing.assert_allclose(res.keypoints[0, 0], [100.0, 25.0])  # x = 0.5 * 200, y = 0.25 * 100
    np.testing.assert_allclose(res.keypoints[0, 16], [25.0, 75.0])
    np.testing.assert_allclose(res.keypoint_score[0, [0, 16]], [0.9, 0.4], rtol=1e-6)
    np.testing.assert_allclose(res.box[0], [40.0, 10.0, 120.0, 90.0])  # x0 y0 x1 y1


def test_a_model_of_another_shape_is_refused_naming_the_file(tmp_path):
    net = MoveNetMultiPose(_fixed_output_model(tmp_path, np.zeros((1, 1, 17, 3), np.float32)))  # MoveNet single-pose
    with pytest.raises(InputError, match=r"model\.json: output of shape \(1, 1, 17, 3\)"):
        net.detect(np.zeros((64, 64, 3), np.uint8))
