import numpy as np
import pytest

from anthrotap.camera import Intrinsics, in_image, project


class TestProject:
    def test_exact_pinhole(self):
        K = Intrinsics(fx=100.0, fy=200.0, cx=10.0, cy=20.0, width=64, height=48)
        xy, front = project(np.array([[1.0, -0.5, 2.0], [0.0, 0.0, 1.0]]), K)
        np.testing.assert_allclose(xy, [[60.0, -30.0], [10.0, 20.0]])
        assert front.all()

    def test_behind_camera_is_nan(self):
        K = Intrinsics.default(64, 48)
        xy, front = project(np.array([[0.1, 0.1, -1.0], [0.1, 0.1, 0.0]]), K)
        assert not front.any() and np.isnan(xy).all()

    def test_batch_shape(self):
        K = Intrinsics.default(64, 48)
        xy, front = project(np.ones((2, 5, 7, 3)), K)
        assert xy.shape == (2, 5, 7, 2) and front.shape == (2, 5, 7)

    def test_bad_shape(self):
        with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
            project(np.ones((4, 2)), Intrinsics.default(8, 8))


class TestIntrinsics:
    def test_default_is_diagonal_focal_centred(self):
        K = Intrinsics.default(640, 360)
        assert K.fx == pytest.approx(np.hypot(640, 360)) and K.fx == K.fy
        assert (K.cx, K.cy) == (319.5, 179.5)

    def test_from_fov(self):
        K = Intrinsics.from_fov(200, 100, 90.0)
        assert K.fx == pytest.approx(100.0)

    def test_scaled_keeps_rays(self):
        K = Intrinsics.default(64, 48)
        K2 = K.scaled(2)
        p = np.array([0.3, -0.2, 2.0])
        a, _ = project(p, K)
        b, _ = project(p, K2)
        np.testing.assert_allclose((b + 0.5) / 2 - 0.5, a, atol=1e-5)

    def test_validation_names_field(self):
        with pytest.raises(ValueError, match="fx"):
            Intrinsics(fx=-1, fy=1, cx=0, cy=0, width=4, height=4)


def test_in_image_edges():
    xy = np.array([[-0.5, -0.5], [9.5, 4.5], [9.6, 0], [np.nan, 1]])
    np.testing.assert_array_equal(in_image(xy, 10, 5), [True, True, False, False])
