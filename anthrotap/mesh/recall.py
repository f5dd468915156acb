"""Recover missed detections of tracked people by re-running the landmark model on crops.

The full-frame detector often misses people who are small or partly hidden. Once a person has a
track, where they should be is known: inside a bridged gap (box interpolated between the
detections around it) and just past either end of the track (box of the nearest detection).
Each such box is cropped, enlarged and re-run through the landmark model; a result is accepted
when its box overlaps the expected one (IoU >= ``min_iou``). A gap is walked inwards from both
of its ends, each side stopping after ``gap_misses`` crops in a row found nobody (a person hidden
for the whole gap costs a few crops, not one per frame; the frames left are bridged as before).
Track ends are extended frame by frame until a crop finds nobody or ``max_extend`` frames are
added.
"""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .._process import worker_threads
from .boxes import box_iou, keypoint_boxes
from .detect import CropDetector, DetectionConfig, MaskPool
from .track import PersonTracks, bridged_frames, predicted_boxes

__all__ = ["RecallConfig", "recover_missed"]


class RecallConfig(BaseModel):
    """Crop-and-rerun settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    min_iou: float = Field(0.3, ge=0, le=1, description="accept a crop result overlapping the expected box this much")
    max_extend: int = Field(30, ge=0, description="frames a track may grow at each end")
    max_gap: int = Field(15, ge=0, description="gaps up to this long are bridged after recovery (as tracking)")
    gap_misses: int = Field(2, ge=0, description="stop walking into a gap from one side after this many crops in "
                            "a row found nobody (0: try every gap frame)")


def _accept(tracks: PersonTracks, p: int, t: int, found, expected_box, min_iou: float) -> bool:
    if found is None or not _fits(found, expected_box, min_iou):
        return False
    xy, conf, world = found
    tracks.keypoints[p, t], tracks.confidence[p, t], tracks.world[p, t] = xy, conf, world
    tracks.observed[p, t] = True
    return True


def _taken(tracks: PersonTracks, p: int, t: int, box, min_iou: float) -> bool:
    """True where another track already has a detection overlapping ``box`` in frame t."""
    others = [q for q in range(tracks.n_people) if q != p and tracks.observed[q, t]]
    if not others:
        return False
    boxes = keypoint_boxes(tracks.keypoints[others, t], tracks.confidence[others, t])
    return bool((box_iou(boxes, box[None]) >= min_iou).any())


def _gaps(tracks: PersonTracks, boxes: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(person, frames) of every bridged gap with a predicted box, frames in time order."""
    out = []
    for p in range(tracks.n_people):
        idx = np.flatnonzero(tracks.bridged[p] & np.isfinite(boxes[p]).all(-1))
        out += [(p, run) for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(run)]
    return out


def _walk_gap(crops: CropDetector, frames_in_gap: np.ndarray, boxes: np.ndarray, min_iou: float, misses: int) -> dict:
    """Crops of one gap, inwards from both ends (alternating), each side stopping after ``misses``
    crops in a row without an accepted person (0: every frame). Returns {t: person} accepted."""
    out, left, right = {}, 0, len(frames_in_gap) - 1
    missed = [0, 0]
    side = 0
    while left <= right and (not misses or min(missed) < misses):
        if misses and missed[side] >= misses:
            side = 1 - side
        i = left if side == 0 else right
        t = int(frames_in_gap[i])
        found = crops.detect(t, boxes[t])
        if found is not None and _fits(found, boxes[t], min_iou):
            out[t] = found
            missed[side] = 0
        else:
            missed[side] += 1
        if side == 0:
            left += 1
        else:
            right -= 1
        side = 1 - side
    return out


def _fits(found, expected_box, min_iou: float) -> bool:
    box = keypoint_boxes(found[0], found[1])
    return bool(np.isfinite(box).all() and box_iou(box, expected_box) >= min_iou)


def _fill_gaps(frames, detection: DetectionConfig, gaps: list, boxes: np.ndarray, config: RecallConfig,
               masks: MaskPool | None) -> tuple[list[dict], int]:
    """:func:`_walk_gap` over every gap, the gaps spread over threads (one model each; mediapipe
    releases the GIL; each gap is walked by one thread, so results do not depend on the split).
    Returns per gap {t: person} and the crops run."""
    if not gaps:  # no model to load
        return [], 0
    n = min(worker_threads(), max(1, len(gaps) // 2))
    parts = [list(range(i, len(gaps), n)) for i in range(n)]

    def run(part):
        with CropDetector(frames, detection, masks) as crops:
            return [_walk_gap(crops, gaps[g][1], boxes[gaps[g][0]], config.min_iou, config.gap_misses)
                    for g in part], crops.crops_run

    if n == 1:
        results = [run(parts[0])]
    else:
        with ThreadPoolExecutor(n) as pool:
            results = list(pool.map(run, parts))
    found = [None] * len(gaps)
    for part, (part_found, _) in zip(parts, results):
        for g, f in zip(part, part_found):
            found[g] = f
    return found, sum(count for _, count in results)


def recover_missed(frames, tracks: PersonTracks, detection: DetectionConfig | None = None,
                   config: RecallConfig | None = None, masks: MaskPool | None = None) -> tuple[PersonTracks, dict]:
    """Fill bridged gaps and extend track ends from crops.

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 RGB, the frames the detections came from
    tracks : person tracks; modified copies are returned, the input is left alone
    masks : a pool that gets the segmentation masks of the people the crops find (or None)

    Returns
    -------
    tracks : PersonTracks with more observed frames
    stats : {"crops": crops run, "recovered_gaps": frames filled inside gaps, "extended": frames added at ends}
    """
    config = config or RecallConfig()
    detection = detection or DetectionConfig()
    tracks = PersonTracks(tracks.keypoints.copy(), tracks.confidence.copy(), tracks.world.copy(),
                          tracks.observed.copy(), tracks.bridged.copy())
    stats = {"crops": 0, "recovered_gaps": 0, "extended": 0}
    if not config.enabled or tracks.n_people == 0:
        return tracks, stats
    T = tracks.observed.shape[1]
    boxes = predicted_boxes(tracks)
    gaps = _gaps(tracks, boxes)
    found, stats["crops"] = _fill_gaps(frames, detection, gaps, boxes, config, masks)
    for (p, _), people in zip(gaps, found):  # each gap frame is its own (p, t): order-free
        for t, person in people.items():
            stats["recovered_gaps"] += _accept(tracks, p, t, person, boxes[p, t], config.min_iou)
    with CropDetector(frames, detection, masks) as crops:  # extending a track end goes frame by frame
        for p in range(tracks.n_people):
            for step in (1, -1):
                for _ in range(config.max_extend):
                    idx = np.flatnonzero(tracks.observed[p])
                    t_edge = idx[-1] if step == 1 else idx[0]
                    t = t_edge + step
                    box = keypoint_boxes(tracks.keypoints[p, t_edge], tracks.confidence[p, t_edge])
                    if not 0 <= t < T or not np.isfinite(box).all() or _taken(tracks, p, t, box, config.min_iou):
                        break
                    if not _accept(tracks, p, t, crops.detect(t, box), box, config.min_iou):
                        break
                    stats["extended"] += 1
        stats["crops"] += crops.crops_run
    tracks.bridged = bridged_frames(tracks.observed, config.max_gap)
    return tracks, stats
