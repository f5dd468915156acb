"""Label quality of an annotation of a synthetic scene against its ground truth.

Used by ``bench/label_quality.py`` and the end-to-end tests. Tracks are indexed as in
:mod:`anthrotap.pipeline` (n = p * Q + q).
"""

import numpy as np

from ..camera import project
from ..metrics import position_accuracy, trajectory_complexity, trajectory_diversity
from ..pipeline import Annotation, project_tracks
from .scene import SyntheticScene, ground_truth_visibility

__all__ = ["GroundTruth", "ground_truth_tracks", "label_quality", "align_people", "ERROR_PX_256"]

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
    """Exact tracks and visibility of the sampled vertices of every person (N = P * Q)."""
    P, T = scene.vertices.shape[:2]
    ids = np.asarray(vertex_ids, np.int64)
    projected = project_tracks(scene.vertices, np.ones((P, T), bool), ids, scene.intrinsics)

    def per_track(vis):  # (P, T, Q) -> (N, T), track n = p * Q + q
        return vis.transpose(0, 2, 1).reshape(P * len(ids), T) & projected.in_view

    vis = per_track(ground_truth_visibility(scene, ids))
    vis_people = per_track(ground_truth_visibility(scene, ids, with_occluders=False)) if scene.occluders else vis.copy()
    return GroundTruth(projected.tracks, vis, vis_people)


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
