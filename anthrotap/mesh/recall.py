"""Recover missed detections of tracked people by re-running the landmark model on crops.

The full-frame detector often misses people who are small or partly hidden. Once a person has a
track, where they should be is known: inside a bridged gap (box interpolated between the
detections around it) and just past either end of the track (box of the nearest detection).
Each such box is cropped, enlarged and re-run through the landmark model; a result is accepted
when its box overlaps the expected one (IoU >= ``min_iou``). A gap is walked inwards from both
of its ends, each side stopping after ``gap_misses`` crops in a row found nobody (a person hidden
for the whole gap costs a few crops, not one per frame; the frames left are bridged as before).
Track ends are extended frame by frame until a crop finds nobody or ``max_extend`` frames are
added. Where the crop finds nobody, the end is followed the way mediapipe follows a person
(``follow_turns``, LiteRT runtime): the landmark model alone on ROIs round the last
observation (from its landmarks, and squares round its box) turned a quarter at a time (a
person upside down in a flip, on their side on the floor: the person detector misses them),
then frame by frame on the ROI its own auxiliary landmarks give; where the person followed lands
on a track that begins there, the two are joined. Not followed: ends whose box touches another
track's (a ROI there may slide onto the other person) or the frame's left or right edge (a
person leaving); a run of fewer than ``follow_min_run`` followed frames that leads into no
other track is not kept.

Where a track end meets another track (the person went behind someone: the crop there shows the
one in front, whose track has them), the crop is run again with the other people's own
segmentation masks (from the detection runs' pool) inpainted away (``paint_others``), so the
landmark model sees what is left of the person behind; a find with most of its sure landmarks
on the painted pixels is refused.

Every crop's find is also refused where it is someone another track already holds in that frame
(its landmarks within ``duplicate_distance`` of that track's, as the tracker merges duplicates):
an interpolated box inside a gap, or a box past an end, may overlap the other person where two
people cross, and the crop then finds the other person again.
"""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .._process import worker_threads
from .boxes import box_iou, box_overlap, keypoint_boxes
from .detect import CropDetector, DetectionConfig, MaskPool
from .landmarks import BLAZEPOSE_NAMES
from .track import PersonTracks, _pair_cost, bridged_frames, predicted_boxes

__all__ = ["RecallConfig", "recover_missed"]

_SHOULDERS = (BLAZEPOSE_NAMES.index("left_shoulder"), BLAZEPOSE_NAMES.index("right_shoulder"))
_HIPS = (BLAZEPOSE_NAMES.index("left_hip"), BLAZEPOSE_NAMES.index("right_hip"))


class RecallConfig(BaseModel):
    """Crop-and-rerun settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    min_iou: float = Field(0.3, ge=0, le=1, description="accept a crop result overlapping the expected box this much")
    max_extend: int = Field(30, ge=0, description="frames a track may grow at each end")
    max_gap: int = Field(15, ge=0, description="gaps up to this long are bridged after recovery (as tracking)")
    gap_misses: int = Field(2, ge=0, description="stop walking into a gap from one side after this many crops in "
                            "a row found nobody (0: try every gap frame)")
    follow_turns: int = Field(4, ge=0, le=16, description=(
        "where a track end's crop finds nobody, try the landmark model alone on square ROIs round the "
        "last box turned by 1/n of a turn each (n ROIs per size; 0: off), then on the ROI its landmarks give for "
        "the next frame: follows people through flips and floor moves, whom the person detector misses "
        "(LiteRT runtime only; docs/mesh_recovery.md, '2026-12-22')"))
    follow_scales: tuple[float, ...] = Field((1.6, 2.0), min_length=1, description=(
        "also try square ROIs round the last box, these times the track's median box side over its 10 observed "
        "frames nearest the end (the landmark model finds a person only in a ROI within ~20% of their size)"))
    follow_min_presence: float = Field(0.5, ge=0, le=1, description="a followed ROI holds someone when the "
                                       "landmark model's pose flag reaches this")
    follow_min_size: float = Field(0.3, ge=0, description="a followed person's keypoint box must be at least "
                                   "this share of the track's median box side (in a tucked flip ~0.5)")
    follow_min_run: int = Field(3, ge=1, description="frames followed past an end are kept only if there are at "
                                "least this many, or they lead into another track (a frame or two past an end, "
                                "e.g. someone going behind an occluder, found the wrong person on the renders)")
    follow_min_frames: int = Field(5, ge=1, description="tracks observed in fewer frames are not followed "
                                   "(specks)")
    paint_others: bool = Field(True, description=(
        "where a track end meets another track (boxes touching) and the crop there finds nobody new, crop again "
        "with the other people's segmentation masks painted out: finds the person behind in a crossing "
        "(needs the mask pool; docs/mesh_recovery.md, '2026-12-22, night')"))
    duplicate_distance: float | None = Field(0.15, ge=0, description=(
        "refuse a crop's find whose landmarks lie within this many box diagonals (mean distance, as the tracker's "
        "duplicate_distance) of another track's observation in the frame: the other person found again where "
        "two people cross (docs/mesh_recovery.md, '2026-12-23'); None: no such check (the rule before)"))
    paint_max_hidden: float = Field(0.5, ge=0, le=1, description=(
        "a person found on a painted crop is kept only if at most this share of their sure landmarks (confidence "
        ">= 0.5) lie on the painted pixels (more: landmarks guessed where the person in front was)"))


def _accept(tracks: PersonTracks, p: int, t: int, found, expected_box, min_iou: float,
            duplicate_distance: float | None = None, stats: dict | None = None) -> bool:
    """Give track p the person ``found`` in frame t where their box overlaps ``expected_box`` and
    (``duplicate_distance`` not None) no other track holds them there (counted in
    ``stats["held_by_others"]``)."""
    if found is None or not _fits(found, expected_box, min_iou):
        return False
    if duplicate_distance is not None and _held_by_other(tracks, p, t, found, duplicate_distance):
        if stats is not None:
            stats["held_by_others"] += 1
        return False
    xy, conf, world = found
    tracks.keypoints[p, t], tracks.confidence[p, t], tracks.world[p, t] = xy, conf, world
    tracks.observed[p, t] = True
    return True


def _held_by_other(tracks: PersonTracks, p: int, t: int, found, distance: float, min_confidence: float = 0.3) -> bool:
    """True where ``found`` (xy (33, 2), confidence (33,), world) lies within ``distance`` (mean
    landmark distance over the other's box diagonal, either labelling) of a track other than p
    observed in frame t: the same person as that track's observation."""
    others, boxes = _others_at(tracks, p, t)
    if not others:
        return False
    xy, conf = np.asarray(found[0], np.float64), np.asarray(found[1])
    box = keypoint_boxes(xy, conf, min_confidence)
    ok = (conf >= min_confidence) & np.isfinite(xy).all(-1)
    kp_o = tracks.keypoints[others, t].astype(np.float64)
    ok_o = (tracks.confidence[others, t] >= min_confidence) & np.isfinite(kp_o).all(-1)
    cost = _pair_cost(kp_o, ok_o, boxes, xy[None], ok[None], box[None], 0.0)[:, 0]
    return bool((cost < distance).any())


def _others_at(tracks: PersonTracks, p: int, t: int) -> tuple[list[int], np.ndarray]:
    """The tracks other than p observed in frame t, and their keypoint boxes (n, 4)."""
    others = [q for q in range(tracks.n_people) if q != p and tracks.observed[q, t]]
    return others, keypoint_boxes(tracks.keypoints[others, t], tracks.confidence[others, t])


def _taken(tracks: PersonTracks, p: int, t: int, box, min_iou: float) -> bool:
    """True where another track already has a detection overlapping ``box`` in frame t."""
    others, boxes = _others_at(tracks, p, t)
    return bool(others) and bool((box_iou(boxes, box[None]) >= min_iou).any())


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


def _body_roi(xy, confidence, min_confidence: float = 0.3):
    """mediapipe's ROI round a person from their 33 landmarks (xy (33, 2) px, confidence (33,)):
    centred on the hip centre, turned so that the hips-to-shoulders direction points up, its side
    2.5 times the farthest sure landmark's distance from the hip centre (the landmark model's own
    next-frame ROI comes from two auxiliary landmarks this follows). None without sure hips and
    shoulders."""
    from .blazepose import Roi

    ok = (np.asarray(confidence) >= min_confidence) & np.isfinite(xy).all(-1)
    if not ok[list(_SHOULDERS + _HIPS)].all():
        return None
    hip, shoulder = xy[list(_HIPS)].mean(0), xy[list(_SHOULDERS)].mean(0)
    up = shoulder - hip
    radius = np.linalg.norm(xy[ok] - hip, axis=-1).max()
    if not np.linalg.norm(up) > 0 or not radius > 0:
        return None
    return Roi.from_points(hip, hip + up / np.linalg.norm(up) * radius)


def _median_side(tracks: PersonTracks, p: int, step: int) -> float:
    """Median over track p's 10 observed frames nearest its end (``step`` 1) or start (-1) of
    the longer side of its keypoint box (NaN if none)."""
    obs = np.flatnonzero(tracks.observed[p])
    near = obs[-10:] if step == 1 else obs[:10]
    b = keypoint_boxes(tracks.keypoints[p, near], tracks.confidence[p, near])
    with np.errstate(all="ignore"):
        return float(np.nanmedian(np.maximum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]))) if len(near) else float("nan")


def _turned(roi, turns: int) -> list:
    """``roi`` turned by 1/``turns`` of a turn each (as it is first)."""
    from .blazepose import Roi

    return [Roi(roi.cx, roi.cy, roi.size, roi.rotation + 2 * np.pi * k / turns) for k in range(turns)]


def _follow(crops: CropDetector, tracks: PersonTracks, p: int, t: int, step: int, side: float, pose,
            config: RecallConfig, since: int | None = None):
    """Look for track p in frame t with the landmark model alone: on ``pose``'s next ROI (the
    previous frame's followed pose, if any); else on the ROI the track's landmarks in the frame
    before (``step`` 1; after: -1) give (:func:`_body_roi`) and on squares of ``follow_scales``
    times ``side`` (the track's median box side) round its box there, each turned by 1 /
    ``follow_turns`` of a turn at a time: the first with a pose flag of 0.9, else the surest. A
    person found counts when their box's centre lies within the ROI that found it and their box's
    longer side is at least ``follow_min_size`` times ``side``; they are accepted (written into
    the track) when no other track is observed there (box IoU < ``min_iou``).

    Returns (pose, None) for an accepted pose; (None, q) where the person found is where track q
    begins (``step`` 1; ends, -1; at the earliest in frame ``since``, where following began:
    :func:`_met`), i.e. track q is this person; (None, None) if nobody was found."""
    from .blazepose import Roi

    rois = [pose.next_roi] if pose is not None else []
    edge = t - step
    body = _body_roi(tracks.keypoints[p, edge], tracks.confidence[p, edge])
    if body is not None:
        rois += _turned(body, config.follow_turns)
    box = keypoint_boxes(tracks.keypoints[p, edge], tracks.confidence[p, edge])
    if np.isfinite(box).all() and np.isfinite(side):
        centre = (box[:2] + box[2:]) / 2
        for scale in config.follow_scales:
            rois += _turned(Roi(float(centre[0]), float(centre[1]), float(scale * side), 0.0), config.follow_turns)

    starts = []  # tracks begun where the person followed is: the same person

    def inside(found, pose) -> bool:
        found_box = keypoint_boxes(found[0], found[1])
        if not np.isfinite(found_box).all():
            return False
        centre = np.array([(found_box[0] + found_box[2]) / 2, (found_box[1] + found_box[3]) / 2])
        if np.abs(centre - [pose.roi.cx, pose.roi.cy]).max() > pose.roi.size / 2:
            return False
        if not max(found_box[2] - found_box[0], found_box[3] - found_box[1]) >= config.follow_min_size * side:
            return False  # landmarks heaped on a few pixels (a person leaving at the frame's edge)
        if _taken(tracks, p, t, found_box, config.min_iou):
            q = _met(tracks, p, t, step, found_box, config.min_iou, since)
            if q is not None:
                starts.append(q)  # the frame is that track's
            return False
        return True

    got = crops.follow(t, rois, config.follow_min_presence, inside, first=int(pose is not None))
    if starts:
        return None, starts[0]
    if got is None:
        return None, None
    found, pose = got
    xy, conf, world = found
    tracks.keypoints[p, t], tracks.confidence[p, t], tracks.world[p, t] = xy, conf, world
    tracks.observed[p, t] = True
    return pose, None


def _accept_painted(crops: CropDetector, masks: MaskPool, tracks: PersonTracks, p: int, t: int, box,
                    config: RecallConfig, stats: dict | None = None) -> bool:
    """Crop round ``box`` in frame t again with the other tracks whose boxes touch it there painted
    out (their masks from the pool), and give track p the person found. False (track p left alone)
    where nobody is found, the find's box is not over ``box`` (IoU < ``min_iou``), or more than
    ``paint_max_hidden`` of its sure landmarks lie on painted pixels."""
    others, boxes = _others_at(tracks, p, t)
    if not others:
        return False
    near = box_overlap(boxes, box[None]) > 0
    H, W = crops.frames.shape[1:3]
    hidden = masks.cover(t, boxes[near], (H, W)) if near.any() else None
    if hidden is None:
        return False
    found = crops.detect(t, box, hidden)
    if found is None:
        return False
    xy, conf = found[0], found[1]
    sure = (conf >= 0.5) & np.isfinite(xy).all(-1)
    ij = np.clip(np.round(xy[sure]).astype(int), 0, [W - 1, H - 1])
    if sure.any() and hidden[ij[:, 1], ij[:, 0]].mean() > config.paint_max_hidden:
        return False
    return _accept(tracks, p, t, found, box, config.min_iou, config.duplicate_distance, stats)  # checks the box too


def _near_someone(tracks: PersonTracks, p: int, t: int, box) -> bool:
    """True where another track observed in frame t, t - 1 or t + 1 has a box touching ``box``
    (track p's in frame t): a person lost beside someone else is not followed (a ROI there may
    slide onto the other; crossings are the re-linking's)."""
    for u in range(max(t - 1, 0), min(t + 2, tracks.observed.shape[1])):
        others, boxes = _others_at(tracks, p, u)
        if others and (box_overlap(boxes, box[None]) > 0).any():
            return True
    return False


def _met(tracks: PersonTracks, p: int, t: int, step: int, box, min_iou: float, since: int | None = None) -> int | None:
    """The one track observed in frame t over ``box`` (IoU >= ``min_iou``: track p's box in the
    frame before, ``step`` 1, or after, -1) that begins there (``step`` 1: observed nowhere before
    frame ``since``, the first frame track p was followed into, t by default; -1: nowhere after
    it), or None."""
    others, boxes = _others_at(tracks, p, t)
    if not others:
        return None
    over = [q for q, hit in zip(others, box_iou(boxes, box[None]) >= min_iou) if hit]
    if len(over) != 1:
        return None
    q = over[0]
    seen = np.flatnonzero(tracks.observed[q])
    since = t if since is None else since
    return q if (seen[0] >= since if step == 1 else seen[-1] <= since) else None


def _merge(tracks: PersonTracks, p: int, q: int) -> None:
    """Move track q's observations into track p where p has none (in frames both observe, p's
    followed pose is kept: q's stray detections before its own run); q is left empty."""
    at = tracks.observed[q] & ~tracks.observed[p]
    tracks.keypoints[p, at], tracks.confidence[p, at], tracks.world[p, at] = \
        tracks.keypoints[q, at], tracks.confidence[q, at], tracks.world[q, at]
    tracks.observed[p] |= at
    tracks.observed[q] = False
    tracks.keypoints[q], tracks.confidence[q], tracks.world[q] = np.nan, 0.0, np.nan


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
    stats : {"crops": crops run (landmark runs on followed ROIs included), "recovered_gaps": frames filled
        inside gaps, "extended": frames added at ends, "followed": of those, frames found by following,
        "painted": of those, frames found on crops with the other people painted out, "held_by_others": finds
        refused because another track holds that person in the frame (``duplicate_distance``), "merged": tracks
        joined to the one followed into their start (or, backwards, their end)}
    """
    config = config or RecallConfig()
    detection = detection or DetectionConfig()
    tracks = PersonTracks(tracks.keypoints.copy(), tracks.confidence.copy(), tracks.world.copy(),
                          tracks.observed.copy(), tracks.bridged.copy())
    stats = {"crops": 0, "recovered_gaps": 0, "extended": 0, "followed": 0, "painted": 0, "held_by_others": 0,
             "merged": 0}
    if not config.enabled or tracks.n_people == 0:
        return tracks, stats
    T, W = tracks.observed.shape[1], frames.shape[2]  # frames: (T, H, W, 3)
    boxes = predicted_boxes(tracks)
    gaps = _gaps(tracks, boxes)
    found, stats["crops"] = _fill_gaps(frames, detection, gaps, boxes, config, masks)
    # each gap frame is its own (p, t), judged against the tracks as they came in: order-free
    held = [{t for t, person in people.items() if config.duplicate_distance is not None
             and _held_by_other(tracks, p, t, person, config.duplicate_distance)} for (p, _), people in zip(gaps, found)]
    stats["held_by_others"] = sum(len(refused) for refused in held)
    for (p, _), people, refused in zip(gaps, found, held):
        for t, person in people.items():
            if t not in refused:
                stats["recovered_gaps"] += _accept(tracks, p, t, person, boxes[p, t], config.min_iou)
    with CropDetector(frames, detection, masks) as crops:  # extending a track end goes frame by frame
        follow = config.follow_turns > 0 and crops.can_follow
        paint = config.paint_others and masks is not None
        runs: list[list] = []  # [track, frames followed, led into another track] per followed stretch
        for p in range(tracks.n_people):
            followable = follow and tracks.observed[p].sum() >= config.follow_min_frames
            for step in (1, -1):
                pose = None  # the last followed pose: its next ROI is where to look first
                side = _median_side(tracks, p, step)
                run: list = []  # this end's stretch of followed frames (an entry of runs)
                for _ in range(config.max_extend):
                    idx = np.flatnonzero(tracks.observed[p])
                    if not len(idx):  # merged into another track
                        break
                    t_edge = idx[-1] if step == 1 else idx[0]
                    t = t_edge + step
                    box = keypoint_boxes(tracks.keypoints[p, t_edge], tracks.confidence[p, t_edge])
                    if not 0 <= t < T or not np.isfinite(box).all():
                        break
                    q, since = None, run[1][0] if run else t  # since: the stretch's first followed frame
                    taken = _taken(tracks, p, t, box, config.min_iou)  # another track has a detection there
                    if taken and pose is not None:
                        q = _met(tracks, p, t, step, box, config.min_iou, since)
                        if q is None:
                            break
                    elif pose is None and not taken and _accept(tracks, p, t, crops.detect(t, box), box,
                                                                config.min_iou, config.duplicate_distance, stats):
                        stats["extended"] += 1
                        continue
                    elif pose is None and paint and _accept_painted(crops, masks, tracks, p, t, box, config, stats):
                        stats["extended"] += 1  # the person behind, found with the one in front painted out
                        stats["painted"] += 1
                        continue
                    elif taken or not followable or (pose is None and (_near_someone(tracks, p, t_edge, box)
                                                                       or box[0] < 1 or box[2] > W - 2)):
                        break  # taken, beside someone, or leaving the frame: not followed
                    else:
                        pose, q = _follow(crops, tracks, p, t, step, side, pose, config, since)
                    if q is not None:  # followed into where another track begins: one person
                        _merge(tracks, p, q)
                        stats["merged"] += 1
                        for r in runs:  # the stretches of both tracks led somewhere
                            if r[0] in (p, q):
                                r[0], r[2] = p, True
                        pose, run = None, []
                        continue
                    if pose is None:
                        break
                    if not run:
                        run = [p, [], False]
                        runs.append(run)
                    run[1].append(t)
                    stats["extended"] += 1
                    stats["followed"] += 1
        for owner, frames_followed, led in runs:  # a frame or two past an end, leading nowhere: not trusted
            if not led and 0 < len(frames_followed) < config.follow_min_run:
                f = frames_followed
                tracks.keypoints[owner, f], tracks.confidence[owner, f], tracks.world[owner, f] = np.nan, 0.0, np.nan
                tracks.observed[owner, f] = False
                stats["extended"] -= len(f)
                stats["followed"] -= len(f)
        stats["crops"] += crops.crops_run
    if stats["merged"]:
        tracks = tracks.select(tracks.observed.any(1))
    tracks.bridged = bridged_frames(tracks.observed, config.max_gap)
    return tracks, stats
