"""Label quality of an annotation of a synthetic scene against its ground truth.

Used by ``bench/label_quality.py`` and the end-to-end tests. Tracks are indexed as in
:mod:`anthrotap.pipeline` (n = p * Q + q).
"""

import numpy as np

from ..camera import project
from ..metrics import position_accuracy, trajectory_complexity, trajectory_diversity
from ..pipeline import Annotation
from .referee import pinhole, rendered_truth
from .scene import SyntheticScene

__all__ = ["GroundTruth", "ground_truth_tracks", "label_quality", "align_people", "identity_figures", "named_people",
           "ERROR_PX_256"]

#: A label is wrong when it is further than this from the truth at the 256-px scale.
ERROR_PX_256 = 4.0


class GroundTruth:
    """True tracks (N, T, 2), visibility with and without scene occluders (N, T)."""

    def __init__(self, tracks, visible, visible_people_only):
        self.tracks = tracks
        self.visible = visible
        self.visible_people_only = visible_people_only

    @property
    def hidden_by_scene(self) -> np.ndarray:
        """(N, T) bool: visible among people alone, hidden by a scene occluder."""
        return self.visible_people_only & ~self.visible


def ground_truth_tracks(scene: SyntheticScene, vertex_ids) -> GroundTruth:
    """True tracks and visibility of the sampled vertices of every person (N = P * Q), from the
    renderer (:func:`~anthrotap.synth.referee.rendered_truth`: depth and face-id buffers and the
    pinhole formula), not from the projection and ray casting under test."""
    truth = rendered_truth(scene, vertex_ids)
    people = rendered_truth(scene, vertex_ids, with_occluders=False) if scene.occluders else truth
    return GroundTruth(truth.tracks.astype(np.float32), truth.visible, people.visible.copy())


def label_quality(annotation: Annotation, truth: GroundTruth, size_hw) -> dict:
    """Before/after-filtering quality figures.

    Returns a dict with ``before`` and ``after`` sub-dicts (visibility accuracy, delta0..delta4,
    delta_avg, share of erroneous transitions among visible labelled transitions, complexity,
    diversity, labelled points) and the filter's ``erroneous_removed``, ``good_kept`` and
    ``tracks_kept`` shares.
    """
    proj = annotation.projected
    H, W = size_hw
    scale = np.array([256.0 / W, 256.0 / H])
    err = np.linalg.norm((proj.tracks - truth.tracks) * scale, axis=-1)
    err = np.where(np.isfinite(err), err, np.inf)
    wrong = (err > ERROR_PX_256) | truth.hidden_by_scene  # (N, T): label wrong as a visible point
    exists = annotation.filtered.exists
    vis = annotation.visible
    candidate = exists & vis[:, :-1] & vis[:, 1:]  # transitions that would train as visible pairs
    bad = candidate & (wrong[:, :-1] | wrong[:, 1:])
    good = candidate & ~bad & truth.visible[:, :-1] & truth.visible[:, 1:]
    valid = annotation.filtered.valid_transition
    kept_pairs = candidate & valid & annotation.label_visible[:, :-1] & annotation.label_visible[:, 1:]

    def summary(label_vis, pairs):
        judged = proj.tracked
        acc = float((label_vis == truth.visible)[judged].mean()) if judged.any() else float("nan")
        pos = position_accuracy(proj.tracks, truth.tracks, label_vis, size_hw)
        n_pairs = int(pairs.sum())
        return {
            "visibility_accuracy": acc,
            **{k: pos[k] for k in ("delta0", "delta1", "delta2", "delta3", "delta4", "delta_avg")},
            "labelled_points": pos["count"],
            "erroneous_share": float((pairs & bad).sum() / n_pairs) if n_pairs else float("nan"),
            "complexity": trajectory_complexity(proj.tracks, label_vis, size_hw),
            "diversity": trajectory_diversity(proj.tracks, label_vis, size_hw),
        }

    return {
        "before": summary(vis, candidate),
        "after": summary(annotation.label_visible, kept_pairs),
        "erroneous_removed": float((bad & ~valid).sum() / bad.sum()) if bad.any() else float("nan"),
        "good_kept": float((good & valid).sum() / good.sum()) if good.any() else float("nan"),
        "tracks_kept": float(annotation.filtered.keep.mean()),
        "erroneous_transitions": int(bad.sum()),
        "good_transitions": int(good.sum()),
    }


def align_people(vertices, tracked, scene: SyntheticScene, stride: int = 50):
    """Put recovered people in the scene's person order (Hungarian on mean 2D vertex distance).

    Parameters
    ----------
    vertices : (P, T, V, 3) recovered camera-frame vertices (NaN where not tracked)
    tracked : (P, T) bool
    scene : the scene with Pg people

    Returns
    -------
    vertices : (Pg, T, V, 3) float32, NaN for scene people nobody was matched to
    tracked : (Pg, T) bool
    matches : list of (recovered p, scene g)
    """
    from scipy.optimize import linear_sum_assignment

    Pg, T = scene.vertices.shape[:2]
    P = vertices.shape[0]
    pick = np.arange(0, scene.vertices.shape[2], stride)
    truth, _ = project(scene.vertices[:, :, pick], scene.intrinsics)
    est, _ = project(vertices[:, :, pick], scene.intrinsics)
    cost = np.full((max(P, 1), Pg), 1e9)
    for p in range(P):
        if tracked[p].any():
            for g in range(Pg):
                cost[p, g] = np.nanmean(np.linalg.norm(est[p, tracked[p]] - truth[g, tracked[p]], axis=-1))
    out_v = np.full(scene.vertices.shape, np.nan, np.float32)
    out_t = np.zeros((Pg, T), bool)
    matches = []
    for p, g in zip(*linear_sum_assignment(cost)):
        if p < P and cost[p, g] < 1e8:
            out_v[g], out_t[g] = vertices[p], tracked[p]
            matches.append((int(p), int(g)))
    return out_v, out_t, matches


#: FIT keypoint pairs that a left-right mirror exchanges (shoulders .. big toes; the face is left out).
_MIRROR_PAIRS = (("left_shoulder", "right_shoulder"), ("left_elbow", "right_elbow"), ("left_wrist", "right_wrist"),
                 ("left_hip", "right_hip"), ("left_knee", "right_knee"), ("left_ankle", "right_ankle"),
                 ("left_heel", "right_heel"), ("left_big_toe", "right_big_toe"))


def identity_figures(vertices, tracked, scene: SyntheticScene, keypoints_of, min_in_view: float = 0.5,
                     stride: int = 50, visible_share=None, min_shown: float = 0.25) -> dict:
    """Identity, recall and mirroring of recovered people against the scene, frame by frame.

    Each frame, tracked recovered people are matched to scene people (Hungarian on the mean 2D
    distance of every ``stride``-th vertex, refused above a third of the person's box height).

    Parameters
    ----------
    vertices : (P, T, V, 3) recovered camera-frame vertices (NaN where not tracked)
    tracked : (P, T) bool
    scene : the scene (Pg people)
    keypoints_of : callable (B, V, 3) vertices -> (B, K, 3) keypoints named as
        :data:`anthrotap.mesh.landmarks.FIT_NAMES` (the body model's regressor)
    visible_share : optional (Pg, T) share of each scene person's sampled vertices the renderer
        shows (a person alone in view shows about half: the rest faces away)

    Returns
    -------
    dict: ``person_frames_in_view`` (scene people with at least ``min_in_view`` of their vertices
    in the image), ``meshed_share`` (those with a matched mesh), ``identity_switches`` (a recovered
    track's matched scene person changes: the track jumps to someone else), ``track_changes`` (a
    scene person's matched track changes: fragmentation and switches), ``tracks_per_person``
    (distinct tracks matched to each scene person in at least 3 frames), with ``visible_share``
    also ``person_frames_shown`` and ``meshed_share_shown`` (the same over in-view person-frames
    showing at least ``min_shown`` of their vertices, i.e. not mostly hidden behind others), ``mirrored_share``
    (matched person-frames whose keypoints lie closer to the truth mirrored left-right than to the
    truth: limbs on the wrong side), ``false_tracks`` (recovered tracks never matched).
    """
    from scipy.optimize import linear_sum_assignment

    from ..mesh.landmarks import FIT_NAMES

    K = scene.intrinsics
    Pg, T = scene.vertices.shape[:2]
    P = vertices.shape[0]
    pick = np.arange(0, scene.vertices.shape[2], stride)
    truth = np.stack([pinhole(scene.vertices[:, t, pick], K.fx, K.fy, K.cx, K.cy) for t in range(T)], 1)
    inside = (truth[..., 0] >= 0) & (truth[..., 0] < K.width) & (truth[..., 1] >= 0) & (truth[..., 1] < K.height)
    in_view = inside.mean(-1) >= min_in_view  # (Pg, T)
    height = np.ptp(truth[..., 1], axis=-1)  # (Pg, T)
    left = [FIT_NAMES.index(a) for a, _ in _MIRROR_PAIRS]
    right = [FIT_NAMES.index(b) for _, b in _MIRROR_PAIRS]
    match = np.full((Pg, T), -1)
    mirrored = []
    for t in range(T):
        live = np.flatnonzero(tracked[:, t])
        if not len(live):
            continue
        est = pinhole(np.asarray(vertices[live, t])[:, pick], K.fx, K.fy, K.cx, K.cy)
        cost = np.nanmean(np.linalg.norm(est[:, None] - truth[None, :, t], axis=-1), -1)  # (L, Pg)
        cost = np.where(cost < height[None, :, t] / 3, cost, 1e9)
        for r, g in zip(*linear_sum_assignment(cost)):
            if cost[r, g] < 1e9:
                match[g, t] = live[r]
        for g in np.flatnonzero(match[:, t] >= 0):
            kp_est = pinhole(keypoints_of(np.asarray(vertices[match[g, t], t])[None])[0], K.fx, K.fy, K.cx, K.cy)
            kp_gt = pinhole(keypoints_of(scene.vertices[g, t][None])[0], K.fx, K.fy, K.cx, K.cy)
            flipped = kp_gt.copy()
            flipped[left], flipped[right] = kp_gt[right], kp_gt[left]
            sel = left + right
            direct = np.linalg.norm(kp_est[sel] - kp_gt[sel], axis=-1).mean()
            mirror = np.linalg.norm(kp_est[sel] - flipped[sel], axis=-1).mean()
            mirrored.append(bool(mirror < 0.5 * direct))
    switches, fragments, per_person = 0, 0, []
    for g in range(Pg):
        seq = match[g][match[g] >= 0]
        fragments += int((seq[1:] != seq[:-1]).sum())
        ids, counts = np.unique(seq, return_counts=True)
        per_person.append(int((counts >= 3).sum()))
    for p in range(P):  # a track that moves from one scene person to another
        seq = np.array([int(np.flatnonzero(match[:, t] == p)[0]) for t in range(T) if (match[:, t] == p).any()])
        switches += int((seq[1:] != seq[:-1]).sum()) if len(seq) else 0
    n_view = int(in_view.sum())
    shown = {}
    if visible_share is not None:
        mask = in_view & (np.asarray(visible_share) >= min_shown)
        shown = {"person_frames_shown": int(mask.sum()),
                 "meshed_share_shown": float((match >= 0)[mask].mean()) if mask.any() else float("nan")}
    return {"person_frames_in_view": n_view, **shown,
            "meshed_share": float(((match >= 0) & in_view).sum() / n_view) if n_view else float("nan"),
            "identity_switches": switches, "track_changes": fragments, "tracks_per_person": per_person,
            "mirrored_share": float(np.mean(mirrored)) if mirrored else float("nan"),
            "false_tracks": int(len(set(range(P)) - set(match[match >= 0].tolist())))}


def named_people(keypoints, confidence, observed, truth, max_share: float = 0.15, min_confidence: float = 0.5) -> np.ndarray:
    """Which scene person each tracked observation's landmarks name.

    Parameters
    ----------
    keypoints : (P, T, 33, 2) BlazePose landmarks of P tracks, pixels
    confidence : (P, T, 33)
    observed : (P, T) bool
    truth : (S, T, K, 2) each scene person's projected regressor keypoints, named as
        :data:`anthrotap.mesh.landmarks.FIT_NAMES`

    Returns
    -------
    (P, T) int: the scene person whose keypoints the observation's sure landmarks (confidence >=
    ``min_confidence``, at least 3) lie nearest, mean distance under ``max_share`` of that person's
    keypoint height; -1 where none, or not observed.
    """
    from ..mesh.landmarks import BLAZEPOSE_TO_FIT

    height = np.maximum(np.ptp(truth[..., 1], axis=-1), 1.0)  # (S, T)
    out = np.full(observed.shape, -1)
    for p, t in zip(*np.nonzero(observed)):
        xy, ok = keypoints[p, t][BLAZEPOSE_TO_FIT], confidence[p, t][BLAZEPOSE_TO_FIT] >= min_confidence
        if ok.sum() < 3:
            continue
        d = np.linalg.norm(xy[ok][None] - truth[:, t][:, ok], axis=-1).mean(-1) / height[:, t]
        out[p, t] = int(np.argmin(d)) if d.min() < max_share else -1
    return out
