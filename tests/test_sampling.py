import numpy as np

from anthrotap.sampling import bilinear_sample


def test_linear_field_is_reproduced_exactly(rng):
    H, W = 7, 9
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    field = np.stack([2 * x + 3 * y + 1, -x + 0.5 * y], -1)
    pts = np.stack([rng.uniform(0, W - 1, 50), rng.uniform(0, H - 1, 50)], 1)
    values, inside = bilinear_sample(field, pts)
    np.testing.assert_allclose(values[:, 0], 2 * pts[:, 0] + 3 * pts[:, 1] + 1, rtol=1e-5)
    np.testing.assert_allclose(values[:, 1], -pts[:, 0] + 0.5 * pts[:, 1], rtol=1e-5, atol=1e-5)
    assert inside.all()


def test_integer_positions_are_pixel_centres():
    field = np.arange(12, dtype=np.float32).reshape(3, 4, 1)
    values, _ = bilinear_sample(field, np.array([[0, 0], [3, 2], [1, 2]], float))
    np.testing.assert_array_equal(values[:, 0], [0, 11, 9])


def test_outside_and_nan_are_flagged():
    field = np.ones((4, 4, 2), np.float32)
    values, inside = bilinear_sample(field, np.array([[-0.1, 1], [1, 3.01], [np.nan, 0], [3, 3]]))
    np.testing.assert_array_equal(inside, [False, False, False, True])
    np.testing.assert_array_equal(values[2], [0, 0])
