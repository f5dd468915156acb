"""Pinhole camera: intrinsics and the projection Pi.

Convention
----------
Camera frame: x right, y down, z forward, metres. Pixel coordinates are (x, y) with pixel
centres at integer coordinates: pixel (0, 0) covers [-0.5, 0.5] x [-0.5, 0.5] and the image
spans [-0.5, W - 0.5] x [-0.5, H - 0.5].

Default for videos with unknown intrinsics (``Intrinsics.default``): focal length equal to the
image diagonal in pixels, f = sqrt(W^2 + H^2) (about 58 degrees horizontal field of view at 16:9,
the usual prior of video HMR methods such as WHAM and TRAM), square pixels, principal point at
the image centre ((W - 1) / 2, (H - 1) / 2).
"""

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Intrinsics", "project", "in_image"]

#: Points closer to the camera plane than this (metres) are treated as behind the camera.
MIN_DEPTH_M = 1e-6


class Intrinsics(BaseModel):
    """Pinhole intrinsics K of one video (constant over time)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fx: float = Field(gt=0, description="focal length in x, pixels")
    fy: float = Field(gt=0, description="focal length in y, pixels")
    cx: float = Field(description="principal point x, pixels (pixel centres at integers)")
    cy: float = Field(description="principal point y, pixels")
    width: int = Field(gt=0, description="image width W in pixels")
    height: int = Field(gt=0, description="image height H in pixels")

    @classmethod
    def default(cls, width: int, height: int) -> "Intrinsics":
        """Intrinsics for a video whose camera is unknown (see the module docstring)."""
        f = math.hypot(width, height)
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Intrinsics with horizontal field of view ``hfov_deg`` and a centred principal point."""
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the same camera for an image resized by ``factor``."""
        return Intrinsics(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=max(1, round(self.width * factor)),
            height=max(1, round(self.height * factor)),
        )


def project(points, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels, x = Pi(v).

    Parameters
    ----------
    points : (..., 3) float
        Camera-frame points in metres.
    intrinsics : Intrinsics

    Returns
    -------
    xy : (..., 2) float32
        Pixel coordinates; NaN for points at or behind the camera plane.
    in_front : (...) bool
        True where z > MIN_DEPTH_M.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[-1:] != (3,):
        raise ValueError(f"points: expected shape (..., 3), got {pts.shape}")
    z = pts[..., 2]
    in_front = z > MIN_DEPTH_M
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(in_front, z, np.nan)
        x = intrinsics.fx * pts[..., 0] / zs + intrinsics.cx
        y = intrinsics.fy * pts[..., 1] / zs + intrinsics.cy
    return np.stack([x, y], axis=-1).astype(np.float32), in_front


def in_image(xy, width: int, height: int) -> np.ndarray:
    """Whether pixel positions lie inside the image [-0.5, W-0.5] x [-0.5, H-0.5].

    Parameters
    ----------
    xy : (..., 2) float
    width, height : int

    Returns
    -------
    inside : (...) bool
        False for NaN positions.
    """
    xy = np.asarray(xy)
    if xy.shape[-1:] != (2,):
        raise ValueError(f"xy: expected shape (..., 2), got {xy.shape}")
    x, y = xy[..., 0], xy[..., 1]
    with np.errstate(invalid="ignore"):
        return (x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)
