"""Person boxes from keypoints and their overlap (shared by detection, tracking and recall)."""

import warnings

import numpy as np

__all__ = ["keypoint_boxes", "box_iou", "box_overlap"]


def keypoint_boxes(keypoints, confidence, min_confidence: float = 0.3) -> np.ndarray:
    """Axis-aligned boxes of confident keypoints.

    Parameters
    ----------
    keypoints : (..., K, 2) pixel xy
    confidence : (..., K)

    Returns
    -------
    boxes : (..., 4) float64 x0, y0, x1, y1 (NaN where no keypoint is confident)
    """
    kp = np.asarray(keypoints, np.float64)
    ok = (np.asarray(confidence) >= min_confidence) & np.isfinite(kp).all(-1)
    x = np.where(ok, kp[..., 0], np.nan)
    y = np.where(ok, kp[..., 1], np.nan)
    with warnings.catch_warnings():  # all-NaN rows give NaN boxes, which is what we want
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.stack([np.nanmin(x, -1), np.nanmin(y, -1), np.nanmax(x, -1), np.nanmax(y, -1)], -1)


def box_iou(a, b) -> np.ndarray:
    """IoU of boxes a (..., 4) and b (..., 4) (x0, y0, x1, y1), broadcast; NaN boxes give 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    union = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1]) + (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1]) - inter
    with np.errstate(all="ignore"):
        iou = inter / union
    return np.nan_to_num(iou, nan=0.0)


def box_overlap(a, b) -> np.ndarray:
    """Intersection over the smaller box's area of boxes a (..., 4) and b (..., 4), broadcast;
    1 when one box lies inside the other. NaN boxes give 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])
    with np.errstate(all="ignore"):
        out = iw * ih / np.minimum(area(a), area(b))
    return np.nan_to_num(out, nan=0.0)
