"""Person silhouettes for the fit: BlazePose's segmentation mask of each tracked person.

The landmark model also outputs a person segmentation mask. For every observed frame of a track
that touches no other track (box IoU <= ``max_contact_iou``: where people overlap, a mask may
hold both, and the parts of a person hidden behind another are outside their mask), the mask is
the one the detection runs kept (:class:`~anthrotap.mesh.detect.MaskPool`: full frame, tiles and
crop re-runs all run with masks on, so this costs no extra model runs) whose person box overlaps
the track's most (IoU >= ``min_iou``). Without a pool (detections made without masks), the square
crop around the person is re-run with masks on instead. Masks are stored at ``side`` x ``side``
over a square of ``crop_scale`` times the person's box (its box in frame pixels beside it).
:mod:`.fit` pulls the projected mesh into the mask and the mask onto the mesh.
"""

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .._checks import as_frames
from .boxes import box_iou, keypoint_boxes
from .detect import DetectionConfig, MaskPool, _landmarker, _mp_image, _people, square_crop
from .track import PersonTracks

__all__ = ["SilhouetteConfig", "Silhouettes", "person_silhouettes", "mask_pool"]


class SilhouetteConfig(BaseModel):
    """Silhouette term settings (masks and their weight in the fit)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    weight: float = Field(5.0, ge=0, description="weight of the silhouette terms (1: about 10 keypoints' 2D term)")
    side: int = Field(64, ge=16, le=256, description="masks are stored at this size over the crop square")
    crop_scale: float = Field(1.3, ge=1.0, description="crop side / person box side")
    min_iou: float = Field(0.3, ge=0, le=1)
    max_contact_iou: float = Field(0.05, ge=0, le=1, description="frames overlapping another track more get no mask")
    vertices: int = Field(128, ge=8, description="mesh vertices projected into the mask (farthest-point sampled)")
    mask_points: int = Field(48, ge=4, description="mask outline pixels the mesh outline must reach, per frame")
    start: float = Field(0.5, ge=0, lt=1, description="the term joins the whole-track fit after this share of its steps")


class Silhouettes:
    """Masks of P tracks over T frames: ``mask`` (P, T, S, S) float32 in [0, 1], ``box`` (P, T, 4)
    frame pixels of the crop square (x0, y0, x1, y1), ``ok`` (P, T) bool."""

    def __init__(self, mask, box, ok):
        self.mask, self.box, self.ok = mask, box, ok


#: The mask re-runs use mediapipe's default confidences (what the silhouette term was measured with).
_MASK_CONFIDENCE = dict(min_detection_confidence=0.5, min_presence_confidence=0.5, min_tracking_confidence=0.5)


def mask_pool(config: SilhouetteConfig | None = None) -> MaskPool:
    """An empty pool for the detection runs, of this config's mask size and square."""
    config = config or SilhouetteConfig()
    return MaskPool(config.side, config.crop_scale)


def _uncontacted(tracks: PersonTracks, boxes: np.ndarray, max_contact_iou: float):
    """(p, t) of observed person-frames whose box overlaps no other observed track's more than
    ``max_contact_iou``, frame by frame."""
    for t in range(tracks.observed.shape[1]):
        people = np.flatnonzero(tracks.observed[:, t] & np.isfinite(boxes[:, t]).all(-1))
        for p in people:
            others = [q for q in people if q != p]
            if others and (box_iou(boxes[others, t], boxes[p, t][None]) > max_contact_iou).any():
                continue
            yield p, t


def person_silhouettes(frames, tracks: PersonTracks, detection: DetectionConfig | None = None,
                       config: SilhouetteConfig | None = None, masks: MaskPool | None = None) -> Silhouettes:
    """Segmentation masks of every observed, uncontacted person-frame (see the module docs):
    from ``masks`` (the detection runs' pool) when given, else by re-running the crops."""
    config = config or SilhouetteConfig()
    detection = detection or DetectionConfig()
    frames = as_frames(frames)
    P, T = tracks.observed.shape
    S = config.side
    out = Silhouettes(np.zeros((P, T, S, S), np.float32), np.full((P, T, 4), np.nan, np.float32), np.zeros((P, T), bool))
    if not config.enabled or P == 0:
        return out
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)
    if masks is not None:
        if masks.side != S:
            raise ValueError(f"mask pool of side {masks.side}, silhouettes of side {S}")
        for p, t in _uncontacted(tracks, boxes, config.max_contact_iou):
            found = masks.best(t, boxes[p, t], config.min_iou)
            if found is not None:
                out.box[p, t], out.mask[p, t] = found
                out.ok[p, t] = True
        return out
    with _landmarker(detection.model_copy(update=_MASK_CONFIDENCE), video_mode=False, num_poses=1, masks=True) as landmarker:
        frame, frame_t = None, -1
        for p, t in _uncontacted(tracks, boxes, config.max_contact_iou):
            if frame_t != t:  # read once, only if someone in it needs a mask
                frame, frame_t = np.asarray(frames[t]), t
            square = square_crop(frame, boxes[p, t], config.crop_scale, detection.crop_side)
            if square is None:
                continue
            crop, left, top, size = square
            result = landmarker.detect(_mp_image(crop))
            found = _people(result, np.array([size, size], np.float64), np.array([left, top], np.float64))
            if not found or not result.segmentation_masks:
                continue
            if box_iou(keypoint_boxes(found[0][0], found[0][1]), boxes[p, t]) < config.min_iou:
                continue
            mask = result.segmentation_masks[0].numpy_view()
            out.mask[p, t] = cv2.resize(np.asarray(mask, np.float32), (S, S), interpolation=cv2.INTER_AREA)
            out.box[p, t] = (left, top, left + size, top + size)
            out.ok[p, t] = True
    return out
