"""Person identity over time: per-frame detections -> person tracks (the paper's p).

Frame by frame, each live track predicts where its keypoints go (constant velocity) and is
matched to the frame's detections by Hungarian assignment on a cost that mixes the mean
keypoint distance (in units of the person's box diagonal) and 1 - box IoU. Matches costlier
than ``max_cost`` are refused. A track unseen for more than ``max_gap`` frames ends; shorter
gaps are bridged (same identity; the frames are marked ``bridged``). Tracks observed in fewer
than ``min_track_frames`` frames are dropped. Near-duplicate detections of one person in a frame
are merged first. :func:`drop_stray_ends` drops a track's first or last frame whose box is far
bigger than its next ones (landmarks strewn round a person mid-flip, taken by the tracker
because the person was inside the box).
"""

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import linear_sum_assignment

from .boxes import box_iou, keypoint_boxes
from .detect import Detections
from .landmarks import BLAZEPOSE_FLIP

__all__ = ["TrackingConfig", "PersonTracks", "track_people", "bridged_frames", "predicted_boxes", "drop_short_tracks",
           "drop_stray_ends"]

_BIG = 1e6


class TrackingConfig(BaseModel):
    """Identity tracking stage settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_cost: float = Field(1.0, gt=0, description="refuse matches above this cost")
    iou_weight: float = Field(0.5, ge=0, description="weight of (1 - box IoU) in the cost")
    max_gap: int = Field(15, ge=0, description="bridge gaps up to this many frames; longer ones end the track")
    min_track_frames: int = Field(10, ge=1, description="drop tracks observed in fewer frames (mesh recovery "
                                  "counts them after crop re-runs)")
    min_height_px: float = Field(16.0, ge=0, description="drop tracks whose median keypoint box is less tall (px): "
                                 "pose-like specks in foliage or texture, too small to label")
    min_confidence: float = Field(0.3, ge=0, le=1, description="keypoints below this do not count for matching")
    duplicate_distance: float = Field(0.15, ge=0, description="merge detections closer than this (box diagonals)")
    stray_growth: float | None = Field(1.5, gt=1, description="drop a track's first or last observation whose "
                                       "keypoint box's diagonal is more than this times the median of the track's "
                                       "next 5 observed boxes and overlaps the nearest of them by IoU < 0.3 (a "
                                       "detection with landmarks strewn round the person, mid-flip: it hid where "
                                       "the bundled sample's landing track begins); None: keep every frame "
                                       "(drop_stray_ends)")


@dataclass
class PersonTracks:
    """Keypoints per person track; P tracks over T frames."""

    keypoints: np.ndarray  #: (P, T, 33, 2) float32 pixel xy, NaN where not observed
    confidence: np.ndarray  #: (P, T, 33) float32, 0 where not observed
    world: np.ndarray  #: (P, T, 33, 3) float32 metric hip-centred landmarks, NaN where not observed
    observed: np.ndarray  #: (P, T) bool, detected in frame t
    bridged: np.ndarray  #: (P, T) bool, inside a bridged gap (identity kept, no detection)

    @property
    def n_people(self) -> int:
        return int(self.observed.shape[0])

    @property
    def span(self) -> np.ndarray:
        """(P, T) bool: observed or bridged."""
        return self.observed | self.bridged

    def select(self, keep) -> "PersonTracks":
        """The tracks where ``keep`` (P,) bool is True, in order."""
        return PersonTracks(self.keypoints[keep], self.confidence[keep], self.world[keep], self.observed[keep],
                            self.bridged[keep])


def _pair_cost(pred_kp, pred_ok, pred_box, det_kp, det_ok, det_box, iou_weight, with_mirrored: bool = False):
    """(A, B) cost between A predicted people and B detections (and, if ``with_mirrored``, an
    (A, B) bool: the mirrored labelling gave the keypoint term).

    The keypoint term is the smaller of the detection as labelled and mirrored left-right
    (33 BlazePose landmarks): the detector swaps left and right for runs of frames, which must
    not end a track (:mod:`.orientation` repairs the labels afterwards).
    """
    diag = np.hypot(pred_box[:, 2] - pred_box[:, 0], pred_box[:, 3] - pred_box[:, 1])
    means = []
    flips = [None, BLAZEPOSE_FLIP] if det_kp.shape[-2] == len(BLAZEPOSE_FLIP) else [None]
    for perm in flips:
        kp, ok = (det_kp, det_ok) if perm is None else (det_kp[..., perm, :], det_ok[..., perm])
        both = pred_ok[:, None] & ok[None]  # (A, B, K)
        dist = np.linalg.norm(np.nan_to_num(pred_kp[:, None] - kp[None]), axis=-1)
        n = both.sum(-1)
        with np.errstate(all="ignore"):
            means.append(np.where(n >= 3, (dist * both).sum(-1) / n / np.maximum(diag, 1.0)[:, None], _BIG))
    cost = np.minimum.reduce(means) + iou_weight * (1 - box_iou(pred_box[:, None], det_box[None]))
    return (cost, means[-1] < means[0]) if with_mirrored else cost


def _merge_duplicates(kp, ok, conf, boxes, threshold) -> list[int]:
    """Indices of the detections to keep in one frame (the more confident of near-duplicates)."""
    order = np.argsort(-conf.mean(-1))
    keep: list[int] = []
    for m in order:
        if not keep:
            keep.append(int(m))
            continue
        cost = _pair_cost(kp[keep], ok[keep], boxes[keep], kp[m:m + 1], ok[m:m + 1], boxes[m:m + 1], 0.0)[:, 0]
        if not (cost < threshold).any():
            keep.append(int(m))
    return keep


def track_people(detections: Detections, config: TrackingConfig | None = None) -> PersonTracks:
    """Link per-frame detections into person tracks.

    Returns
    -------
    PersonTracks, ordered by first frame.
    """
    config = config or TrackingConfig()
    T = detections.n_frames
    boxes_all = keypoint_boxes(detections.keypoints, detections.confidence, config.min_confidence)  # (T, M, 4)
    ok_all = (detections.confidence >= config.min_confidence) & np.isfinite(detections.keypoints).all(-1)
    tracks: list[dict] = []  # each: frames {t: m}, last kp, velocity, last t
    for t in range(T):
        n = int(detections.count[t])
        kp, ok = detections.keypoints[t, :n].astype(np.float64), ok_all[t, :n]
        boxes = boxes_all[t, :n]
        valid = [m for m in range(n) if np.isfinite(boxes[m]).all() and ok[m].sum() >= 3]
        valid = [valid[i] for i in _merge_duplicates(kp[valid], ok[valid], detections.confidence[t, valid],
                                                     boxes[valid], config.duplicate_distance)] if valid else []
        live = [tr for tr in tracks if t - tr["last_t"] <= config.max_gap + 1]
        matched_det: set[int] = set()
        if live and valid:
            pred_kp = np.stack([tr["kp"] + tr["vel"] * (t - tr["last_t"]) for tr in live])
            pred_ok = np.stack([tr["ok"] for tr in live])
            pred_box = np.stack([tr["box"] + np.tile(tr["vel_c"], 2) * (t - tr["last_t"]) for tr in live])
            cost, mirrored = _pair_cost(pred_kp, pred_ok, pred_box, kp[valid], ok[valid], boxes[valid],
                                        config.iou_weight, with_mirrored=True)
            rows, cols = linear_sum_assignment(np.minimum(cost, _BIG))
            for r, c in zip(rows, cols):
                if cost[r, c] <= config.max_cost:
                    m_kp, m_ok = kp[valid[c]], ok[valid[c]]
                    if mirrored[r, c]:  # follow the labelling that matched (prediction only)
                        m_kp, m_ok = m_kp[BLAZEPOSE_FLIP], m_ok[BLAZEPOSE_FLIP]
                    _update(live[r], t, valid[c], m_kp, m_ok, boxes[valid[c]])
                    matched_det.add(valid[c])
        for m in valid:
            if m not in matched_det:
                tracks.append({"frames": {}, "last_t": t, "kp": kp[m], "ok": ok[m], "box": boxes[m],
                               "vel": np.zeros_like(kp[m]), "vel_c": np.zeros(2)})
                _update(tracks[-1], t, m, kp[m], ok[m], boxes[m])
    tracks = [tr for tr in tracks if len(tr["frames"]) >= config.min_track_frames]
    return _dense(tracks, detections, config.max_gap)


def _update(track: dict, t: int, m: int, kp, ok, box) -> None:
    dt = t - track["last_t"]
    if dt > 0:
        both = ok & track["ok"]
        vel = np.where(both[:, None], (kp - track["kp"]) / dt, 0.0)
        centre = lambda b: np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
        vel_c = (centre(box) - centre(track["box"])) / dt
        track["vel"] = 0.5 * track["vel"] + 0.5 * vel  # smoothed, damps jitter
        track["vel_c"] = 0.5 * track["vel_c"] + 0.5 * vel_c
        track["kp"] = np.where(ok[:, None], kp, track["kp"] + track["vel"] * dt)
        track["ok"] = ok | track["ok"]
    track["box"] = box
    track["last_t"] = t
    track["frames"][t] = m


def _dense(tracks: list[dict], detections: Detections, max_gap: int) -> PersonTracks:
    P, T = len(tracks), detections.n_frames
    K = detections.keypoints.shape[2]
    kp = np.full((P, T, K, 2), np.nan, np.float32)
    conf = np.zeros((P, T, K), np.float32)
    world = np.full((P, T, K, 3), np.nan, np.float32)
    observed = np.zeros((P, T), bool)
    for p, tr in enumerate(sorted(tracks, key=lambda tr: min(tr["frames"]))):
        for t, m in tr["frames"].items():
            kp[p, t], conf[p, t], world[p, t] = detections.keypoints[t, m], detections.confidence[t, m], detections.world[t, m]
            observed[p, t] = True
    return PersonTracks(kp, conf, world, observed, bridged_frames(observed, max_gap))


def bridged_frames(observed: np.ndarray, max_gap: int) -> np.ndarray:
    """(P, T) bool: unobserved frames inside gaps of at most ``max_gap`` frames between observations."""
    bridged = np.zeros_like(observed)
    for p in range(observed.shape[0]):
        idx = np.flatnonzero(observed[p])
        for a, b in zip(idx[:-1], idx[1:]):
            if 1 < b - a <= max_gap + 1:
                bridged[p, a + 1:b] = True
    return bridged


def predicted_boxes(tracks: PersonTracks, min_confidence: float = 0.3) -> np.ndarray:
    """(P, T, 4) boxes: observed where detected, linearly interpolated inside bridged gaps, NaN elsewhere."""
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence, min_confidence)
    out = np.full_like(boxes, np.nan)
    for p in range(tracks.n_people):
        idx = np.flatnonzero(tracks.observed[p] & np.isfinite(boxes[p]).all(-1))
        if len(idx) == 0:
            continue
        span = np.flatnonzero(tracks.span[p])
        for c in range(4):
            out[p, span, c] = np.interp(span, idx, boxes[p, idx, c])
    return out


def drop_short_tracks(tracks: PersonTracks, min_frames: int, min_height_px: float = 0.0) -> PersonTracks:
    """The tracks observed in at least ``min_frames`` frames whose median keypoint-box height
    (observed frames, keypoints of confidence >= 0.3) is at least ``min_height_px`` (order kept)."""
    keep = tracks.observed.sum(1) >= min_frames
    if min_height_px > 0 and tracks.n_people:
        boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)
        heights = np.where(tracks.observed, boxes[..., 3] - boxes[..., 1], np.nan)
        with np.errstate(all="ignore"):
            median = np.array([np.nanmedian(h) if np.isfinite(h).any() else 0.0 for h in heights])
        keep &= median >= min_height_px
    return tracks.select(keep)


def drop_stray_ends(tracks: PersonTracks, max_growth: float | None = 1.5, window: int = 5,
                    max_gap: int = 15) -> tuple[PersonTracks, int]:
    """Drop a track's first or last observation where its keypoint box is far bigger than the
    track's next ``window`` observed boxes: its box's diagonal more than ``max_growth`` times their
    median, and overlapping the nearest of them by box IoU under 0.3. Such a frame is a detection
    of the person with landmarks strewn round them (mid-flip, backlit), or of nobody, that the
    tracker took because the person was inside its box; it hides where the track truly begins.

    Returns the tracks (a copy where any frame is dropped) and the number of frames dropped
    (``max_growth`` None: the tracks as they are, 0).
    """
    if max_growth is None:
        return tracks, 0
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)
    diag = np.hypot(boxes[..., 2] - boxes[..., 0], boxes[..., 3] - boxes[..., 1])
    drop = np.zeros_like(tracks.observed)
    for p in range(tracks.n_people):
        idx = np.flatnonzero(tracks.observed[p])
        if len(idx) <= window:
            continue
        for end, rest in ((idx[0], idx[1:1 + window]), (idx[-1], idx[-1 - window:-1])):
            near = rest[0] if end == idx[0] else rest[-1]
            if (diag[p, end] > max_growth * np.median(diag[p, rest])
                    and box_iou(boxes[p, end], boxes[p, near]) < 0.3):
                drop[p, end] = True
    n = int(drop.sum())
    if not n:
        return tracks, 0
    observed = tracks.observed & ~drop
    kp, conf, world = tracks.keypoints.copy(), tracks.confidence.copy(), tracks.world.copy()
    kp[drop], conf[drop], world[drop] = np.nan, 0.0, np.nan
    return PersonTracks(kp, conf, world, observed, bridged_frames(observed, max_gap)), n
