"""Bilinear sampling of dense 2D fields (optical flow) at sub-pixel positions.

Convention: pixel centres at integer coordinates, so ``field[y, x]`` is the value at (x, y) and
the valid sampling domain is [0, W-1] x [0, H-1]. Positions outside it are reported as outside;
their value is sampled with the position clamped to the domain (border extension).
"""

import numpy as np

__all__ = ["bilinear_sample"]


def bilinear_sample(field: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``field`` at ``points`` with bilinear interpolation.

    Parameters
    ----------
    field : (H, W, C) float
    points : (N, 2) float
        (x, y) pixel positions; NaN allowed.

    Returns
    -------
    values : (N, C) float32
        Interpolated values (0 where the position is NaN).
    inside : (N,) bool
        True where the position is finite and within [0, W-1] x [0, H-1].
    """
    if field.ndim != 3:
        raise ValueError(f"field: expected shape (H, W, C), got {field.shape}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points: expected shape (N, 2), got {pts.shape}")
    H, W, _ = field.shape
    finite = np.isfinite(pts).all(axis=1)
    x = np.where(finite, pts[:, 0], 0.0)
    y = np.where(finite, pts[:, 1], 0.0)
    inside = finite & (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    x = np.clip(x, 0, W - 1)
    y = np.clip(y, 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), max(W - 2, 0))
    y0 = np.minimum(np.floor(y).astype(np.int64), max(H - 2, 0))
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    wx = (x - x0)[:, None]
    wy = (y - y0)[:, None]
    top = field[y0, x0] * (1 - wx) + field[y0, x1] * wx
    bottom = field[y1, x0] * (1 - wx) + field[y1, x1] * wx
    values = (top * (1 - wy) + bottom * wy).astype(np.float32)
    values[~finite] = 0.0
    return values, inside
