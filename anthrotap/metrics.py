"""Metrics over point tracks: trajectory complexity and diversity (Sec. D of the AnthroTAP
paper), TAP-Vid benchmark metrics, and pseudo-label position accuracy against ground truth.

Tracks are points-major: (N, T, 2) xy pixels with (N, T) bool masks, except in
:func:`compute_tapvid_metrics`, which keeps the TAP-Vid reference layout ([b, n, t, 2] tracks,
[b, n, 3] (t, y, x) queries, True = occluded).
"""

import numpy as np

from ._checks import as_array

__all__ = [
    "TAPVID_THRESHOLDS",
    "trajectory_complexity",
    "trajectory_complexity_per_track",
    "trajectory_diversity",
    "compute_tapvid_metrics",
    "position_accuracy",
    "visible_runs",
]

#: Pixel thresholds of TAP-Vid's delta^x (at the 256 x 256 raster).
TAPVID_THRESHOLDS = (1, 2, 4, 8, 16)
#: Fewest points in a visible run that gives an angular acceleration (K >= 3).
MIN_SEGMENT_POINTS = 4


def visible_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous True runs of a (T,) mask as [start, stop) pairs."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def _segment_complexity(points: np.ndarray) -> float:
    """Mean |angular acceleration| of one visible run (K+1, 2) of normalised points."""
    u = np.diff(points, axis=0)  # (K, 2) velocities, dt = 1 frame
    cross = u[:-1, 0] * u[1:, 1] - u[:-1, 1] * u[1:, 0]
    dot = (u[:-1] * u[1:]).sum(axis=1)
    phi = np.unwrap(np.arctan2(cross, dot))  # turning angles theta_k, unwrapped
    alpha = np.diff(phi)  # omega = phi / dt; alpha = diff(omega) / dt
    return float(np.abs(alpha).mean())


def trajectory_complexity_per_track(tracks, visible, size_hw) -> np.ndarray:
    """C_traj of every track: mean C_seg over its visible runs of >= 4 points.

    Parameters
    ----------
    tracks : (N, T, 2) float, pixel xy
    visible : (N, T) bool
    size_hw : (int, int) frame height and width used to normalise (x / W, y / H)

    Returns
    -------
    complexity : (N,) float64, NaN for tracks without a run of >= 4 visible points

    Every run of every track at once: a turning angle needs three consecutive visible points, an
    angular acceleration four; numpy's ``unwrap`` of a run's angles changes a difference only
    where it reaches pi, by whole turns, so each acceleration is the difference of two
    consecutive angles taken into (-pi, pi] there (as :func:`_segment_complexity`, which is the
    per-run reference).
    """
    dims: dict = {}
    X = as_array(tracks, "tracks", "N,T,2", dims, dtype=np.float64)
    vis = as_array(visible, "visible", "N,T", dims).astype(bool) & np.isfinite(X).all(-1)
    N, T = dims["N"], dims["T"]
    out = np.full(N, np.nan)
    if T < MIN_SEGMENT_POINTS:
        return out
    H, W = size_hw
    Xn = np.where(vis[..., None], X, 0.0) / np.array([W, H], np.float64)
    u = np.diff(Xn, axis=1)  # (N, T-1, 2)
    cross = u[:, :-1, 0] * u[:, 1:, 1] - u[:, :-1, 1] * u[:, 1:, 0]
    dot = (u[:, :-1] * u[:, 1:]).sum(-1)
    theta = np.arctan2(cross, dot)  # (N, T-2): the turn at points k..k+2
    dd = np.diff(theta, axis=1)  # (N, T-3): uses points k..k+3
    wrapped = np.mod(dd + np.pi, 2 * np.pi) - np.pi
    wrapped[(wrapped == -np.pi) & (dd > 0)] = np.pi
    alpha = np.abs(np.where(np.abs(dd) < np.pi, dd, wrapped))
    ok = vis[:, :-3] & vis[:, 1:-2] & vis[:, 2:-1] & vis[:, 3:]  # four visible points: one run
    # run ids: a new run starts at every visible point whose predecessor is not visible
    starts = vis & ~np.concatenate([np.zeros((N, 1), bool), vis[:, :-1]], 1)
    run = np.cumsum(starts.ravel()).reshape(N, T) - 1  # (N, T), meaningful where visible
    seg = run[:, :-3][ok]  # the run of each acceleration
    if not len(seg):
        return out
    n_runs = int(run.max()) + 1
    seg_sum = np.bincount(seg, weights=alpha[ok], minlength=n_runs)
    seg_n = np.bincount(seg, minlength=n_runs)
    run_track = np.zeros(n_runs, np.int64)
    run_track[run[starts]] = np.nonzero(starts)[0]
    run_length = np.bincount(run[vis], minlength=n_runs)
    used = np.flatnonzero((seg_n > 0) & (run_length >= MIN_SEGMENT_POINTS))
    per_track_sum = np.bincount(run_track[used], weights=seg_sum[used] / seg_n[used], minlength=N)
    per_track_n = np.bincount(run_track[used], minlength=N)
    has = per_track_n > 0
    out[has] = per_track_sum[has] / per_track_n[has]
    return out


def trajectory_complexity(tracks, visible, size_hw) -> float:
    """Dataset complexity of these trajectories: mean C_traj over tracks having >= 1 segment.

    Shapes as :func:`trajectory_complexity_per_track`. Returns NaN when no track has a segment.
    """
    per_track = trajectory_complexity_per_track(tracks, visible, size_hw)
    valid = np.isfinite(per_track)
    return float(per_track[valid].mean()) if valid.any() else float("nan")


def trajectory_diversity(tracks, visible, size_hw) -> float:
    """D_video: mean over tracks of the RMS distance of the first-visible-centred track to the
    mean centred track.

    Parameters
    ----------
    tracks : (N, T, 2) float, pixel xy
    visible : (N, T) bool
    size_hw : (int, int)

    Returns
    -------
    diversity : float, NaN when no track is visible anywhere
    """
    dims: dict = {}
    X = as_array(tracks, "tracks", "N,T,2", dims, dtype=np.float64)
    vis = as_array(visible, "visible", "N,T", dims).astype(bool) & np.isfinite(X).all(-1)
    H, W = size_hw
    Xn = X / np.array([W, H], np.float64)
    has = vis.any(axis=1)
    if not has.any():
        return float("nan")
    Xn, vis = Xn[has], vis[has]
    first = vis.argmax(axis=1)  # first visible frame of each track
    anchor = Xn[np.arange(len(Xn)), first]  # (N, 2)
    centred = np.where(vis[..., None], Xn - anchor[:, None], 0.0)  # visible t >= t_first only
    count = vis.sum(axis=0)  # (T,)
    mean = centred.sum(axis=0) / np.maximum(count, 1)[:, None]  # M'(t)
    sq = np.where(vis, ((centred - mean[None]) ** 2).sum(-1), 0.0)
    sd = np.sqrt(sq.sum(axis=1) / vis.sum(axis=1))
    return float(sd.mean())


def compute_tapvid_metrics(query_points, gt_occluded, gt_tracks, pred_occluded, pred_tracks, query_mode: str,
                           get_trackwise_metrics: bool = False) -> dict:
    """TAP-Vid metrics, with the keys and values of the benchmark's reference implementation.

    Parameters
    ----------
    query_points : [b, n, 3] float, (t, y, x) in raster coordinates
    gt_occluded : [b, n, t] bool, True = occluded
    gt_tracks : [b, n, t, 2] float, (x, y) in raster coordinates (256 x 256 for the paper)
    pred_occluded : [b, n, t] bool
    pred_tracks : [b, n, t, 2] float
    query_mode : {"first", "strided"}
        'first' evaluates the frames after the query frame; 'strided' every frame but it.
    get_trackwise_metrics : bool
        Per track ([b, n]) instead of per video ([b]).

    Returns
    -------
    dict of arrays: occlusion_accuracy, pts_within_{1,2,4,8,16}, jaccard_{1,2,4,8,16},
    average_jaccard, average_pts_within_thresh.
    """
    dims: dict = {}
    query_points = as_array(query_points, "query_points", "B,N,3", dims)
    gt_occluded = as_array(gt_occluded, "gt_occluded", "B,N,T", dims).astype(bool)
    gt_tracks = as_array(gt_tracks, "gt_tracks", "B,N,T,2", dims)
    pred_occluded = as_array(pred_occluded, "pred_occluded", "B,N,T", dims).astype(bool)
    pred_tracks = as_array(pred_tracks, "pred_tracks", "B,N,T,2", dims)
    axes = (2,) if get_trackwise_metrics else (1, 2)
    T = dims["T"]
    eye = np.eye(T, dtype=np.int32)
    if query_mode == "first":
        frames_after_query = np.cumsum(eye, axis=1) - eye  # row q: 1 for frames > q
    elif query_mode == "strided":
        frames_after_query = 1 - eye  # row q: 1 for every frame but q
    else:
        raise ValueError(f"query_mode: expected 'first' or 'strided', got {query_mode!r}")
    query_frame = np.round(query_points[..., 0]).astype(np.int32)
    evaluated = frames_after_query[query_frame] > 0  # [b, n, t]

    metrics = {
        "occlusion_accuracy": np.sum((pred_occluded == gt_occluded) & evaluated, axis=axes)
        / np.sum(evaluated, axis=axes)
    }
    gt_visible = ~gt_occluded
    pred_visible = ~pred_occluded
    gt_positives = np.sum(gt_visible & evaluated, axis=axes)
    within_all, jaccard_all = [], []
    for thresh in TAPVID_THRESHOLDS:
        within = np.sum(np.square(pred_tracks - gt_tracks), axis=-1) < np.square(thresh)
        correct = within & gt_visible
        frac_within = np.sum(correct & evaluated, axis=axes) / gt_positives
        true_positives = np.sum(correct & pred_visible & evaluated, axis=axes)
        false_positives = np.sum(((~gt_visible) | (~within)) & pred_visible & evaluated, axis=axes)
        jaccard = true_positives / (gt_positives + false_positives)
        metrics[f"pts_within_{thresh}"] = frac_within
        metrics[f"jaccard_{thresh}"] = jaccard
        within_all.append(frac_within)
        jaccard_all.append(jaccard)
    metrics["average_jaccard"] = np.mean(np.stack(jaccard_all, axis=1), axis=1)
    metrics["average_pts_within_thresh"] = np.mean(np.stack(within_all, axis=1), axis=1)
    return metrics


def position_accuracy(pred_tracks, gt_tracks, mask, size_hw, raster: int = 256) -> dict:
    """The paper's pseudo-label accuracy: share of points within 1, 2, 4, 8, 16 px of the ground
    truth after rescaling both to a ``raster`` x ``raster`` image.

    Parameters
    ----------
    pred_tracks, gt_tracks : (N, T, 2) float, pixel xy of the source video
    mask : (N, T) bool, the points to evaluate (e.g. kept, visible labels)
    size_hw : (int, int)
    raster : int

    Returns
    -------
    dict with delta0..delta4 (thresholds 1..16 px), delta_avg and count (points evaluated);
    NaN values when ``mask`` selects nothing.
    """
    dims: dict = {}
    P = as_array(pred_tracks, "pred_tracks", "N,T,2", dims, dtype=np.float64)
    G = as_array(gt_tracks, "gt_tracks", "N,T,2", dims, dtype=np.float64)
    m = as_array(mask, "mask", "N,T", dims).astype(bool)
    H, W = size_hw
    scale = np.array([raster / W, raster / H])
    err = np.linalg.norm((P - G) * scale, axis=-1)[m]
    out = {}
    for k, thresh in enumerate(TAPVID_THRESHOLDS):
        out[f"delta{k}"] = float((err < thresh).mean()) if err.size else float("nan")
    out["delta_avg"] = float(np.mean([out[f"delta{k}"] for k in range(5)])) if err.size else float("nan")
    out["count"] = int(err.size)
    return out
