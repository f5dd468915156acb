"""Identity across crossings and re-entries: cut person tracks where they touch, re-link by appearance.

Frame-to-frame tracking (:mod:`.track`) keeps an identity while a person moves smoothly, but
where two people overlap it may follow the wrong one, and a person who leaves and comes back
(or is hidden longer than ``max_gap``) gets a new track. Here:

1. **Appearance** per observed frame: a hue-saturation-value histogram of the torso (the quadrilateral
   of shoulders and hips) and of the thighs, from the frames at full resolution.
2. **Cut** every track in each episode where its box overlaps another track's (IoU above
   ``contact_iou``), at the frame of the largest overlap: before and after the contact, the
   identities are open again. Also cut (``appearance_cut``) where a track's appearance changes
   into another track's (closer to it by more than ``slide_margin`` than to its own before) with
   no contact near (more than 5 frames from a contact cut): the detector's ROI slid from one
   person onto another. The pieces are tracklets.
3. **Re-link** tracklet ends to later tracklet starts by one assignment (Hungarian): cost =
   Bhattacharyya distance of the mean appearances (end of one, start of the other) + motion
   (distance of the predicted box centre to the start box, in box diagonals, for gaps up to
   ``motion_frames``), the motion term capped at ``reentry_cost`` (what a link past
   ``motion_frames`` pays): a person may come back anywhere, so far from the prediction only
   appearance can justify a link. Links above ``max_cost`` are refused. Two tracklets that
   overlap in time are never linked, nor is a tracklet observed in fewer than ``min_link_frames``
   frames (1 by default: no limit). The histogram's bins are settings (``value_bins=1`` leaves
   brightness out, for people who walk into shade; it confuses people in crowds, so the default
   keeps 4: docs/mesh_recovery.md, '2026-12-18, night').
4. **Swap frames** inside each contact episode: where two tracks are both observed and each
   frame's appearance matches the other track's better (by ``swap_margin``), the two
   observations change tracks (the cut frame itself may hold either person).
5. **Move lone frames** (``move_lone_frames``, off by default): where two people overlap so much that the detector finds only one of
   them per frame, the frame-to-frame tracker puts every find on one track, which then holds
   both people by turns (and its fit, pulled between two bodies, fails). An observation whose
   appearance matches another track's better (by ``swap_margin``) moves to that track when the
   other track is not observed in that frame, is observed within ``lone_window`` frames of it,
   and its nearest observed box overlaps this one (IoU above ``contact_iou``).

The result has the same fields as the input tracks, ordered by first frame.
"""

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import linear_sum_assignment

from .._checks import as_frames
from .boxes import box_iou, keypoint_boxes
from .landmarks import BLAZEPOSE_NAMES
from .track import PersonTracks, bridged_frames

__all__ = ["ReidConfig", "relink_tracks", "appearance_descriptors"]

_I = BLAZEPOSE_NAMES.index
_TORSO = [_I("left_shoulder"), _I("right_shoulder"), _I("right_hip"), _I("left_hip")]
_THIGHS = [(_I("left_hip"), _I("left_knee")), (_I("right_hip"), _I("right_knee"))]


class ReidConfig(BaseModel):
    """Cut-and-relink settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    cut_at_contacts: bool = Field(True, description="cut tracks where they overlap another (else only join ends)")
    contact_iou: float = Field(0.15, ge=0, le=1, description="boxes overlapping this much cut both tracks")
    max_cost: float = Field(0.6, gt=0, description="refuse links costing more")
    motion_weight: float = Field(0.5, ge=0, description="per box diagonal of the predicted start position")
    motion_frames: int = Field(30, ge=0, description="gaps up to this long are also judged by motion")
    reentry_cost: float = Field(0.15, ge=0, description="added to links past motion_frames (appearance alone)")
    min_confidence: float = Field(0.5, ge=0, le=1, description="landmarks outlining the torso must be this sure")
    swap_margin: float = Field(0.1, ge=0, description="appearance gain needed to swap two tracks' observations")
    min_torso_px: float = Field(6.0, ge=1, description="torsos smaller than this (px) give no appearance")
    move_lone_frames: bool = Field(False, description="move a track's observation of someone else to that person's "
                                                       "track where it is not observed (step 5; not the default: "
                                                       "see docs/mesh_recovery.md)")
    hue_bins: int = Field(8, ge=1, le=180, description="appearance histogram bins of hue")
    saturation_bins: int = Field(4, ge=1, le=256, description="appearance histogram bins of saturation")
    value_bins: int = Field(4, ge=1, le=256, description="appearance histogram bins of value (brightness): fewer "
                            "make the appearance less sensitive to lighting (a person walking into shade)")
    min_link_frames: int = Field(1, ge=1, description="pieces observed in fewer frames are linked to nothing (specks "
                                 "found now and then in foliage look alike and stay in place)")
    slide_margin: float = Field(0.1, ge=0, description="an appearance change is a slide onto someone else (and "
                                "cut) only where the look after it is closer to another track's than to its own "
                                "before by more than this (0: closer at all, the rule before 2026-12-22; the "
                                "bundled sample's backlit man came 0.009 closer to the woman's look)")
    lone_window: int = Field(15, ge=1, description="the receiving track must be observed within this many frames")
    appearance_cut: float | None = Field(0.45, gt=0, le=1, description="also cut a track where its appearance "
                                         "changes by more than this (Bhattacharyya distance between the mean "
                                         "appearances of its 5 observed frames before and from a frame, the "
                                         "largest such change within 5 frames) into someone else's (closer to "
                                         "another track's, within motion_frames, by more than slide_margin, "
                                         "than to its own before): where "
                                         "two people pass, the detector's ROI can slide from one onto the other "
                                         "with no other track in contact; the re-link then joins each piece to its "
                                         "own person. None: contacts only (the default before 2026-12-20; "
                                         "docs/mesh_recovery.md, '2026-12-20')")


def _polygon_hist(hsv: np.ndarray, points: np.ndarray, bins: tuple[int, int, int],
                  thickness: int = 0) -> tuple[np.ndarray, int]:
    """Hue-saturation-value histogram (flat, unnormalised; ``bins`` per channel) of the pixels
    inside a polygon (or along a thick line when ``thickness`` > 0), and the pixel count."""
    H, W = hsv.shape[:2]
    x0, y0 = np.floor(points.min(0) - thickness).astype(int)
    x1, y1 = np.ceil(points.max(0) + thickness).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return np.zeros(int(np.prod(bins)), np.float64), 0
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    local = np.round(points - [x0, y0]).astype(np.int32)
    if thickness:
        cv2.line(mask, tuple(int(v) for v in local[0]), tuple(int(v) for v in local[1]), 1, thickness)
    else:
        cv2.fillConvexPoly(mask, local, 1)
    hist = cv2.calcHist([np.ascontiguousarray(hsv[y0:y1, x0:x1])], [0, 1, 2], mask, list(bins),
                        [0, 180, 0, 256, 0, 256])
    return hist.ravel().astype(np.float64), int(mask.sum())


def appearance_descriptors(frames, tracks: PersonTracks, config: ReidConfig | None = None) -> np.ndarray:
    """Per track and frame, an appearance descriptor (torso and thigh colour).

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 RGB, the frames the keypoints are in (read once each)
    tracks : BlazePose-33 person tracks

    Returns
    -------
    (P, T, D) float32 square roots of the normalised histograms (Bhattacharyya coefficient =
    dot product), NaN where not observed or too small to see.
    """
    config = config or ReidConfig()
    frames = as_frames(frames)
    P, T = tracks.observed.shape
    bins = (config.hue_bins, config.saturation_bins, config.value_bins)
    D = 2 * int(np.prod(bins))
    out = np.full((P, T, D), np.nan, np.float32)
    for t in range(T):
        people = np.flatnonzero(tracks.observed[:, t])
        if not len(people):
            continue
        hsv = None
        for p in people:
            kp, conf = tracks.keypoints[p, t], tracks.confidence[p, t]
            if (conf[_TORSO] < config.min_confidence).any() or not np.isfinite(kp[_TORSO]).all():
                continue
            torso = kp[_TORSO].astype(np.float64)
            if np.ptp(torso[:, 1]) < config.min_torso_px:
                continue
            if hsv is None:
                hsv = cv2.cvtColor(np.asarray(frames[t]), cv2.COLOR_RGB2HSV)
            centre = torso.mean(0)
            h_torso, n = _polygon_hist(hsv, centre + 0.8 * (torso - centre), bins)  # inside the outline
            if n < 4:
                continue
            h_legs = np.zeros_like(h_torso)
            width = max(2, int(round(0.25 * np.linalg.norm(torso[0] - torso[1]))))
            for a, b in _THIGHS:
                if conf[a] >= config.min_confidence and conf[b] >= config.min_confidence:
                    h_legs += _polygon_hist(hsv, kp[[a, b]].astype(np.float64), bins, width)[0]
            parts = [h / h.sum() if h.sum() > 0 else h for h in (h_torso, h_legs)]
            weight = np.array([0.6, 0.4]) if parts[1].sum() > 0 else np.array([1.0, 0.0])
            desc = np.concatenate([np.sqrt(w * part) for w, part in zip(weight, parts)])
            out[p, t] = desc
    return out


def _contact_cuts(tracks: PersonTracks, contact_iou: float) -> list[list[int]]:
    """Per track, the frames at which to cut (a piece starts there)."""
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)  # (P, T, 4)
    P, T = tracks.observed.shape
    cuts: list[set] = [set() for _ in range(P)]
    for p in range(P):
        for q in range(p + 1, P):
            both = tracks.observed[p] & tracks.observed[q]
            if not both.any():
                continue
            iou = np.where(both, box_iou(boxes[p], boxes[q]), 0.0)
            touching = iou > contact_iou
            idx = np.flatnonzero(touching)
            if not len(idx):
                continue
            episodes = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
            for ep in episodes:
                t_cut = int(ep[np.argmax(iou[ep])])
                cuts[p].add(t_cut)
                cuts[q].add(t_cut)
    return [sorted(c) for c in cuts]


#: observed frames either side of a frame whose appearances are compared (appearance cuts)
_HALF = 5


def _appearance_cuts(desc: np.ndarray, observed: np.ndarray, threshold: float, half: int = _HALF,
                     min_frames: int = 3) -> list[int]:
    """The frames of one track at which its appearance changes: the distance between the mean
    appearances of the ``half`` observed frames before a frame and the ``half`` from it (each with
    at least ``min_frames`` frames that have one) exceeds ``threshold`` and is the largest within
    ``half`` observed frames either side.

    desc : (T, D) the track's appearance per frame (NaN where none); observed : (T,) bool
    """
    obs = np.flatnonzero(observed)
    change = np.full(len(obs), -1.0)
    for i in range(1, len(obs)):
        before, after = obs[max(0, i - half):i], obs[i:i + half]
        if min(np.isfinite(desc[before]).all(-1).sum(), np.isfinite(desc[after]).all(-1).sum()) < min_frames:
            continue
        change[i] = _distance(_mean_desc(desc, before), _mean_desc(desc, after))
    return [int(obs[i]) for i in range(len(obs))
            if change[i] > threshold and change[i] >= change[max(0, i - half):i + half + 1].max()]


def _onto_someone_else(desc: np.ndarray, observed: np.ndarray, p: int, frames: list[int], window: int,
                       margin: float = 0.0, half: int = _HALF) -> list[int]:
    """Of track ``p``'s appearance changes at ``frames``, those where it changed into someone else:
    the mean appearance of its ``half`` observed frames from the change lies closer to another
    track's (over that track's frames within ``window`` frames of the change), by more than
    ``margin``, than to its own ``half`` frames before. A person who turns or walks into shade
    changes too, but into nobody; a person whose look is washed out by backlight changes into
    nobody in particular (about as far from everyone).

    desc : (P, T, D) appearance per track and frame; observed : (P, T) bool
    """
    obs = np.flatnonzero(observed[p])
    out = []
    for t in frames:
        i = int(np.searchsorted(obs, t))
        before, after = _mean_desc(desc[p], obs[max(0, i - half):i]), _mean_desc(desc[p], obs[i:i + half])
        own = _distance(before, after)
        for q in range(observed.shape[0]):
            near = np.flatnonzero(observed[q])
            near = near[np.abs(near - t) <= window]
            other = _mean_desc(desc[q], near) if q != p and len(near) else None
            if other is not None and _distance(after, other) < own - margin:
                out.append(t)
                break
    return out


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    """Bhattacharyya distance of two descriptors (square roots of normalised histograms)."""
    return float(np.sqrt(max(0.0, 1.0 - float(a @ b))))


def _mean_desc(desc: np.ndarray, frames: np.ndarray) -> np.ndarray | None:
    ok = frames[np.isfinite(desc[frames]).all(-1)]
    if not len(ok):
        return None
    m = desc[ok].mean(0)
    return m / max(np.linalg.norm(m), 1e-9)


def relink_tracks(frames, tracks: PersonTracks, config: ReidConfig | None = None,
                  max_gap: int = 15) -> tuple[PersonTracks, dict]:
    """Cut tracks at contacts and re-link the pieces by appearance and motion.

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 RGB
    tracks : person tracks (left alone; new ones are returned)
    max_gap : gaps bridged in the result (as tracking)

    Returns
    -------
    tracks : PersonTracks, ordered by first frame
    stats : {"tracks_in", "tracklets", "links", "tracks_out", "joined_across_tracks" (links between pieces
        of different input tracks: re-entries joined and swaps undone), "swapped_frames", "moved_frames"}
    """
    config = config or ReidConfig()
    P, T = tracks.observed.shape
    stats = {"tracks_in": P, "tracklets": P, "links": 0, "tracks_out": P, "swapped_frames": 0, "moved_frames": 0}
    if not config.enabled or P == 0:
        return tracks, stats
    desc = appearance_descriptors(frames, tracks, config)
    cuts = _contact_cuts(tracks, config.contact_iou) if config.cut_at_contacts else [[] for _ in range(P)]
    if config.appearance_cut is not None:
        for p in range(P):
            changes = _appearance_cuts(desc[p], tracks.observed[p], config.appearance_cut)
            slides = _onto_someone_else(desc, tracks.observed, p, changes, config.motion_frames, config.slide_margin)
            # a contact already opens the identities where it is: changes near it add nothing
            cuts[p] = sorted(set(cuts[p]) | {t for t in slides if all(abs(t - u) > _HALF for u in cuts[p])})
    pieces = []  # (track, frames)
    for p in range(P):
        obs = np.flatnonzero(tracks.observed[p])
        for part in np.split(obs, np.searchsorted(obs, cuts[p])):
            if len(part):
                pieces.append((p, part))
    n = len(pieces)
    stats["tracklets"] = n
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)
    window = 10  # frames of appearance at each end of a piece

    def centre(b):
        return np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])

    ends, starts = [], []
    for p, part in pieces:
        ends.append(_mean_desc(desc[p], part[-window:]))
        starts.append(_mean_desc(desc[p], part[:window]))
    cost = np.full((n, n), np.inf)
    for i, (p, a) in enumerate(pieces):
        b_end = boxes[p, a[-1]]
        prev = a[-min(len(a), 4)]
        vel = (centre(b_end) - centre(boxes[p, prev])) / max(a[-1] - prev, 1)
        diag = max(np.hypot(b_end[2] - b_end[0], b_end[3] - b_end[1]), 1.0)
        for j, (q, b) in enumerate(pieces):
            if b[0] <= a[-1] or min(len(a), len(b)) < config.min_link_frames:
                continue
            gap = b[0] - a[-1]
            if ends[i] is not None and starts[j] is not None:
                appearance = _distance(ends[i], starts[j])
            else:
                appearance = 0.5  # unknown: only motion can justify the link
            # motion counts up to the re-entry cost: a person may come back anywhere
            movement = config.reentry_cost
            if gap <= config.motion_frames:
                predicted = centre(b_end) + vel * gap
                motion = np.linalg.norm(centre(boxes[q, b[0]]) - predicted) / diag
                movement = min(config.motion_weight * motion, config.reentry_cost)
            c = appearance + movement
            cost[i, j] = c
    # every link, a track's own continuation included, competes in one assignment
    big = 1e6
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, big))
    nxt = {}
    for i, j in zip(rows, cols):
        if cost[i, j] <= config.max_cost:
            nxt[i] = j
    has_prev = set(nxt.values())
    chains = []
    for i in range(n):
        if i in has_prev:
            continue
        chain = [i]
        while chain[-1] in nxt:
            chain.append(nxt[chain[-1]])
        chains.append(chain)
    stats["links"] = len(nxt)
    # rebuild
    K = tracks.keypoints.shape[2]
    Pn = len(chains)
    kp = np.full((Pn, T, K, 2), np.nan, np.float32)
    conf = np.zeros((Pn, T, K), np.float32)
    world = np.full((Pn, T, K, 3), np.nan, np.float32)
    observed = np.zeros((Pn, T), bool)
    new_desc = np.full((Pn, T, desc.shape[-1]), np.nan, np.float32)  # appearance moves with its observation
    order = sorted(range(Pn), key=lambda c: min(pieces[i][1][0] for i in chains[c]))
    joined = 0
    for new, c in enumerate(order):
        owners = []
        for i in chains[c]:
            p, part = pieces[i]
            kp[new, part], conf[new, part], world[new, part] = (tracks.keypoints[p, part], tracks.confidence[p, part],
                                                               tracks.world[p, part])
            observed[new, part] = True
            new_desc[new, part] = desc[p, part]
            owners.append(p)
        joined += int(sum(a != b for a, b in zip(owners[:-1], owners[1:])))
    stats["tracks_out"] = Pn
    stats["joined_across_tracks"] = joined
    out = PersonTracks(kp, conf, world, observed, bridged_frames(observed, max_gap))
    stats["swapped_frames"] = _swap_contact_frames(out, new_desc, config) if config.cut_at_contacts else 0
    if config.move_lone_frames:
        stats["moved_frames"] = _move_lone_frames(out, new_desc, config)
        if stats["moved_frames"]:
            out = PersonTracks(out.keypoints, out.confidence, out.world, out.observed,
                               bridged_frames(out.observed, max_gap))
    return out, stats


def _swap_contact_frames(tracks: PersonTracks, desc: np.ndarray, config: ReidConfig) -> int:
    """Exchange two tracks' observations in contact frames where each fits the other better (in
    place). desc: (P, T, D) appearance of the tracks' observations."""
    P = tracks.n_people
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)
    means = [_mean_desc(desc[p], np.flatnonzero(tracks.observed[p])) for p in range(P)]
    swapped = 0
    for p in range(P):
        for q in range(p + 1, P):
            if means[p] is None or means[q] is None:
                continue
            both = tracks.observed[p] & tracks.observed[q]
            touching = both & (box_iou(boxes[p], boxes[q]) > config.contact_iou)
            for t in np.flatnonzero(touching):
                dp, dq = desc[p, t], desc[q, t]
                if not (np.isfinite(dp).all() and np.isfinite(dq).all()):
                    continue
                stay = _distance(dp, means[p]) + _distance(dq, means[q])
                swap = _distance(dp, means[q]) + _distance(dq, means[p])
                if swap < stay - config.swap_margin:
                    for arr in (tracks.keypoints, tracks.confidence, tracks.world, desc):
                        arr[[p, q], t] = arr[[q, p], t]
                    swapped += 1
    return swapped


def _move_lone_frames(tracks: PersonTracks, desc: np.ndarray, config: ReidConfig) -> int:
    """Move observations that look like another, nearby, unobserved track to it (in place; step 5
    of the module docstring). desc: (P, T, D) appearance of the tracks' observations. Every
    decision is taken on the tracks as they came in; returns the number moved."""
    P = tracks.n_people
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)  # (P, T, 4)
    frames_of = [np.flatnonzero(tracks.observed[p]) for p in range(P)]
    means = [_mean_desc(desc[p], frames_of[p]) for p in range(P)]  # None: no appearance (or no frames)
    moves = {}  # (q, t) -> (distance, p): the best observation for each receiving slot
    for p in range(P):
        if means[p] is None:
            continue
        for t in frames_of[p]:
            d = desc[p, t]
            if not np.isfinite(d).all():
                continue
            best, target = _distance(d, means[p]) - config.swap_margin, None
            for q in range(P):
                if q == p or means[q] is None or tracks.observed[q, t]:
                    continue
                near = frames_of[q][np.argmin(np.abs(frames_of[q] - t))]
                if abs(int(near) - int(t)) > config.lone_window:
                    continue
                if box_iou(boxes[p, t], boxes[q, near]) <= config.contact_iou:
                    continue
                dq = _distance(d, means[q])
                if dq < best:
                    best, target = dq, q
            if target is not None and ((target, t) not in moves or best < moves[(target, t)][0]):
                moves[(target, t)] = (best, p)
    for (q, t), (_, p) in moves.items():
        for arr in (tracks.keypoints, tracks.confidence, tracks.world):
            arr[q, t] = arr[p, t]
        tracks.keypoints[p, t] = np.nan
        tracks.confidence[p, t] = 0.0
        tracks.world[p, t] = np.nan
        tracks.observed[q, t], tracks.observed[p, t] = True, False
    return len(moves)
