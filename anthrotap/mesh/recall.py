"""Recover missed detections of tracked people by re-running the landmark model on crops.

The full-frame detector often misses people who are small or partly hidden. Once a person has a
track, where they should be is known: inside a bridged gap (box interpolated between the
detections around it) and just past either end of the track (box of the nearest detection).
Each such box is cropped, enlarged and re-run through the landmark model; a result is accepted
when its box overlaps the expected one (IoU >= ``min_iou``). Track ends are extended frame by
frame until a crop finds nobody or ``max_extend`` frames are added.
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


def _accept(tracks: PersonTracks, p: int, t: int, found, expected_box, min_iou: float) -> bool:
    if found is None:
        return False
    xy, conf, world = found
    box = keypoint_boxes(xy, conf)
    if not np.isfinite(box).all() or box_iou(box, expected_box) < min_iou:
        return False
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


def _detect_crops(frames, detection: DetectionConfig, requests: list, masks: MaskPool | None = None) -> tuple[list, int]:
    """Run :meth:`CropDetector.detect` for each (t, box), spread over threads (one model each;
    mediapipe releases the GIL). Returns the results in request order and the crops run."""
    if not requests:  # no model to load
        return [], 0
    n = min(worker_threads(), max(1, len(requests) // 8))
    parts = [requests[i::n] for i in range(n)]

    def run(part):
        with CropDetector(frames, detection, masks) as crops:
            return [crops.detect(t, box) for t, box in part], crops.crops_run

    if n == 1:
        results = [run(parts[0])]
    else:
        with ThreadPoolExecutor(n) as pool:
            results = list(pool.map(run, parts))
    found = [None] * len(requests)
    for i, (part_found, _) in enumerate(results):
        found[i::n] = part_found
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
    gaps = list(zip(*np.nonzero(tracks.bridged & np.isfinite(boxes).all(-1))))
    found, stats["crops"] = _detect_crops(frames, detection, [(t, boxes[p, t]) for p, t in gaps], masks)
    for (p, t), person in zip(gaps, found):  # each gap frame is its own (p, t): order-free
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
