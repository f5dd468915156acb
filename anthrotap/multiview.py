"""Calibrated cameras and triangulation, for judging labels of one view by the other views.

Used by ``bench/crossview.py`` (a referee that the code under test does not compute: a label in
one view is compared with the point triangulated from the other views' labels of the same body
vertex, reprojected). Cameras follow OpenCV: x_cam = R X + t, pixel = K distort(x_cam / z).
"""

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

__all__ = ["Camera", "read_qualisys", "triangulate", "undistort_points"]


@dataclass(frozen=True)
class Camera:
    """One calibrated camera (OpenCV model, 4 distortion coefficients k1, k2, p1, p2)."""

    name: str
    K: np.ndarray  #: (3, 3) pixels
    dist: np.ndarray  #: (4,) k1, k2, p1, p2
    R: np.ndarray  #: (3, 3) world -> camera
    t: np.ndarray  #: (3,) metres
    size_wh: tuple  #: image width, height (pixels)

    def scaled(self, factor: float) -> "Camera":
        """The camera of the image resized by ``factor`` (pixel centres at integers)."""
        K = self.K.copy()
        K[:2, :2] *= factor
        K[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5
        w, h = self.size_wh
        return Camera(self.name, K, self.dist, self.R, self.t, (round(w * factor), round(h * factor)))

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) distorted pixels (NaN behind the camera)."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.full((len(pts), 2), np.nan)
        ok = np.isfinite(pts).all(1)
        if ok.any():
            z = pts[ok] @ self.R[2] + self.t[2]
            px, _ = cv2.projectPoints(pts[ok], cv2.Rodrigues(self.R)[0], self.t, self.K, self.dist)
            px = px.reshape(-1, 2)
            px[z <= 0] = np.nan
            out[ok] = px
        return out

    @property
    def P(self) -> np.ndarray:
        """(3, 4) normalised projection [R | t] (for undistorted normalised coordinates)."""
        return np.hstack([self.R, self.t[:, None]])


def read_qualisys(path) -> list[Camera]:
    """Cameras of a Qualisys ``.qca.txt`` calibration (XML), in file order.

    Qualisys stores the camera pose as camera -> world (rotation r_ij by columns, position in mm),
    with the camera looking along its -z and y up, and intrinsics in sub-pixel units of 1/64 px
    (distortion too, as Pose2Sim's converter reads them) on the sensor, offset by the video
    field of view. Converted here to OpenCV's world -> camera with z forward and y down.
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(f"{path}: not a readable Qualisys calibration ({exc})") from None
    cams = []
    flip = np.diag([1.0, -1.0, -1.0])  # rotation by pi about the camera's x axis
    for node in root.findall("cameras/camera"):
        try:
            fov = node.find("fov_video").attrib
            intr = node.find("intrinsic").attrib
            tr = node.find("transform").attrib
            left, top = float(fov["left"]), float(fov["top"])
            w = float(fov["right"]) - left + 1
            h = float(fov["bottom"]) - top + 1
            K = np.array([[float(intr["focalLengthU"]) / 64, 0, float(intr["centerPointU"]) / 64 - left],
                          [0, float(intr["focalLengthV"]) / 64, float(intr["centerPointV"]) / 64 - top],
                          [0, 0, 1]])
            dist = np.array([float(intr[k]) / 64 for k in ("radialDistortion1", "radialDistortion2",
                                                            "tangentalDistortion1", "tangentalDistortion2")])
            M = np.array([[float(tr[f"r{i}{j}"]) for j in (1, 2, 3)] for i in (1, 2, 3)])
            centre = np.array([float(tr[k]) for k in "xyz"]) / 1000
        except (AttributeError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: camera {node.attrib.get('serial', '?')}: missing or bad field ({exc})") from None
        R = flip @ M  # M: rows r_i1 r_i2 r_i3 (camera -> world by columns, so world -> camera by rows)
        t = -R @ centre
        cams.append(Camera(node.attrib.get("serial", f"cam{len(cams)}"), K, dist, R, t, (int(w), int(h))))
    if not cams:
        raise InputError(f"{path}: no cameras")
    return cams


def undistort_points(camera: Camera, pixels: np.ndarray) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 2) normalised undistorted image coordinates."""
    px = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(px, camera.K, camera.dist).reshape(-1, 2)


def triangulate(cameras: list[Camera], pixels: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of N points seen in C cameras.

    Parameters
    ----------
    cameras : C cameras
    pixels : (C, N, 2) distorted pixel coordinates
    valid : (C, N) bool, which views see each point (at least 2 needed)

    Returns
    -------
    (N, 3) world points, NaN where fewer than 2 views are valid
    """
    C, N = valid.shape
    norm = np.stack([undistort_points(cam, np.nan_to_num(pixels[c])) for c, cam in enumerate(cameras)])  # (C, N, 2)
    Ps = np.stack([cam.P for cam in cameras])  # (C, 3, 4)
    rows = np.concatenate([norm[..., 0:1] * Ps[:, None, 2] - Ps[:, None, 0],
                           norm[..., 1:2] * Ps[:, None, 2] - Ps[:, None, 1]], -1).reshape(C, N, 2, 4)
    rows = rows * valid[:, :, None, None]
    A = rows.transpose(1, 0, 2, 3).reshape(N, 2 * C, 4)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1]
    with np.errstate(all="ignore"):
        X = X[:, :3] / X[:, 3:]
    X[valid.sum(0) < 2] = np.nan
    return X
