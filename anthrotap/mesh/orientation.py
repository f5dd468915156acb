"""Left-right labelling of each person track, repaired over time.

BlazePose labels left and right from appearance, frame by frame, and swaps them for runs of
frames: the whole body (it took the person for facing the other way) or one limb pair (crossed
legs, crossed arms). A fit follows the labels, so a swapped run gives a mirrored body: labels on
the wrong leg. Along a track the true labelling moves continuously, while a swap makes left and
right jump onto each other. So each observed frame gets one of four labellings (as detected;
everything swapped with the depth of the world landmarks mirrored, i.e. the person turned
round; legs swapped; arms swapped), and the labelling sequence of the whole track is chosen by
dynamic programming (Viterbi) to minimise

    sum_t  motion(t-1 -> t)  +  bones(t)  +  prior * [labelling(t) != as detected]

where motion is the confidence-weighted mean displacement of the left/right keypoints between
consecutive observed frames, in 2D about the hip centre (per cent of the box height) plus metric
3D world landmarks (cm, weighted ``weight_3d``), divided by the square root of the frame gap;
bones is how far the labelling's metric limb lengths (hip-knee, knee-ankle, shoulder-elbow,
elbow-wrist) are from the track's medians (cm, weighted ``weight_bones``): joining a hip to the
other leg's knee breaks them even where the legs cross in the image. The prior keeps the
detector's labels where nothing can tell (e.g. a track without swaps).
"""

from dataclasses import replace

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .landmarks import BLAZEPOSE_NAMES
from .track import PersonTracks

__all__ = ["OrientationConfig", "repair_left_right", "LABELLINGS", "labelling_permutations"]

#: The labellings tried per frame, in state order (0 = as detected).
LABELLINGS = ("as_detected", "turned", "legs_swapped", "arms_swapped")
_LEGS = ("knee", "ankle", "heel", "foot_index")
_ARMS = ("elbow", "wrist", "pinky", "index", "thumb")
_HIPS = [BLAZEPOSE_NAMES.index("left_hip"), BLAZEPOSE_NAMES.index("right_hip")]
#: Limb segments whose metric length is constant along a track (both sides).
_SEGMENTS = np.array([[BLAZEPOSE_NAMES.index(f"{side}_{a}"), BLAZEPOSE_NAMES.index(f"{side}_{b}")]
                      for side in ("left", "right")
                      for a, b in (("hip", "knee"), ("knee", "ankle"), ("shoulder", "elbow"), ("elbow", "wrist"))])


class OrientationConfig(BaseModel):
    """Left-right repair settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = True
    prior: float = Field(1.0, ge=0, description="cost of relabelling a frame (per cent of box height)")
    weight_3d: float = Field(0.5, ge=0, description="weight of the world-landmark motion (per cm)")
    weight_bones: float = Field(1.0, ge=0, description="weight of limb lengths off the track's median (per cm)")
    min_confidence: float = Field(0.3, ge=0, le=1)


def _mirror_index(names) -> np.ndarray:
    swap = lambda n: n.replace("left", "#").replace("right", "left").replace("#", "right")
    return np.array([names.index(swap(n)) for n in names], np.int64)


def labelling_permutations(names=BLAZEPOSE_NAMES) -> np.ndarray:
    """(4, K) int: landmark k of labelling s is detected landmark ``perm[s, k]``."""
    names = tuple(names)
    full = _mirror_index(names)
    ident = np.arange(len(names))
    part = lambda parts: np.where([any(n.endswith(p) for p in parts) for n in names], full, ident)
    return np.stack([ident, full, part(_LEGS), part(_ARMS)])


def _sided(names=BLAZEPOSE_NAMES) -> np.ndarray:
    return np.array([("left" in n or "right" in n) for n in names])


def repair_left_right(tracks: PersonTracks, config: OrientationConfig | None = None) -> tuple[PersonTracks, dict]:
    """Choose each observed frame's left/right labelling for the whole track.

    Parameters
    ----------
    tracks : BlazePose-33 person tracks (left unchanged; a repaired copy is returned)

    Returns
    -------
    tracks : PersonTracks with keypoints, confidence and world landmarks relabelled
    stats : {"relabelled_frames": {labelling: count}, "person_frames": observed frames}
    """
    config = config or OrientationConfig()
    out = replace(tracks, keypoints=tracks.keypoints.copy(), confidence=tracks.confidence.copy(),
                  world=tracks.world.copy())
    stats = {"relabelled_frames": {name: 0 for name in LABELLINGS[1:]}, "person_frames": int(tracks.observed.sum())}
    if not config.enabled:
        return out, stats
    perm = labelling_permutations()
    sided = _sided()
    S = len(perm)
    for p in range(tracks.n_people):
        frames = np.flatnonzero(tracks.observed[p])
        if len(frames) < 2:
            continue
        kp = tracks.keypoints[p, frames].astype(np.float64)  # (n, 33, 2)
        conf = tracks.confidence[p, frames].astype(np.float64)
        world = np.nan_to_num(tracks.world[p, frames].astype(np.float64))
        # labelling s of frame i: (S, n, 33, ...); "turned" also mirrors the world depth
        kps = kp[:, perm].transpose(1, 0, 2, 3)
        confs = conf[:, perm].transpose(1, 0, 2)
        worlds = world[:, perm].transpose(1, 0, 2, 3).copy()
        worlds[1, ..., 2] *= -1
        ok = (conf >= config.min_confidence) & np.isfinite(kp).all(-1)
        ys = np.where(ok, kp[..., 1], np.nan)
        with np.errstate(all="ignore"):
            height = np.nan_to_num(np.nanmax(ys, -1) - np.nanmin(ys, -1), nan=50.0)
        height = np.maximum(height, 20.0)
        # 2D relative to the hip centre (the same under every labelling): the motion that matters
        # is the limbs' about the body, not the body's across the image
        hip = kp[:, _HIPS].mean(1)  # (n, 2)
        rel = kps - np.where(np.isfinite(hip), hip, 0.0)[None, :, None]
        # transition costs between frames i-1 and i: (n-1, S, S)
        a_kp, b_kp = rel[:, :-1], rel[:, 1:]
        a_w, b_w = worlds[:, :-1], worlds[:, 1:]
        a_c, b_c = confs[:, :-1], confs[:, 1:]
        w = (a_c[:, None] >= config.min_confidence) & (b_c[None] >= config.min_confidence) & sided  # (S, S, n-1, 33)
        w = w & np.isfinite(a_kp[:, None]).all(-1) & np.isfinite(b_kp[None]).all(-1)
        d2 = np.linalg.norm(np.nan_to_num(a_kp[:, None] - b_kp[None]), axis=-1)  # (S, S, n-1, 33)
        d3 = np.linalg.norm(a_w[:, None] - b_w[None], axis=-1) * 100
        scale = 100.0 / ((height[:-1] + height[1:]) / 2)  # per cent of box height
        per = d2 * scale[None, None, :, None] + config.weight_3d * d3
        n_w = w.sum(-1)
        with np.errstate(all="ignore"):
            motion = np.where(n_w > 0, (per * w).sum(-1) / n_w, 0.0)  # (S, S, n-1)
        motion = motion / np.sqrt(np.diff(frames))[None, None]
        # limb lengths: a labelling that joins a hip to the other side's knee breaks them
        seg_ok = (confs[:, :, _SEGMENTS] >= config.min_confidence).all(-1)  # (S, n, 8)
        length = np.linalg.norm(worlds[:, :, _SEGMENTS[:, 0]] - worlds[:, :, _SEGMENTS[:, 1]], axis=-1) * 100
        seen = (seg_ok[0] & np.isfinite(length[0])).any(0)  # (8,) segments confidently seen at least once
        typical = np.full(seen.shape, np.nan)  # (8,) cm, as detected; NaN: never seen, no term
        typical[seen] = np.nanmedian(np.where(seg_ok[0][:, seen], length[0][:, seen], np.nan), 0)
        with np.errstate(all="ignore"):
            off = np.abs(length - np.nan_to_num(typical)[None, None])
            bones = np.where(seg_ok & np.isfinite(typical), off, 0.0).sum(-1) / np.maximum(seg_ok.sum(-1), 1)
        unary = np.full((S, len(frames)), config.prior) + config.weight_bones * bones  # (S, n)
        unary[0] -= config.prior
        # Viterbi
        cost = unary[:, 0].copy()
        back = np.zeros((len(frames) - 1, S), np.int64)
        for i in range(len(frames) - 1):
            total = cost[:, None] + motion[:, :, i]  # from state a to b
            back[i] = total.argmin(0)
            cost = total.min(0) + unary[:, i + 1]
        states = np.empty(len(frames), np.int64)
        states[-1] = int(cost.argmin())
        for i in range(len(frames) - 2, -1, -1):
            states[i] = back[i, states[i + 1]]
        for s in range(1, S):
            sel = frames[states == s]
            if not len(sel):
                continue
            stats["relabelled_frames"][LABELLINGS[s]] += int(len(sel))
            i = np.flatnonzero(states == s)
            out.keypoints[p, sel] = kps[s, i]
            out.confidence[p, sel] = confs[s, i]
            wl = tracks.world[p, sel][:, perm[s]].copy()
            if LABELLINGS[s] == "turned":
                wl[..., 2] *= -1
            out.world[p, sel] = wl
    return out, stats
