"""Optical-flow filtering of pseudo-labelled tracks (Sec. C of the AnthroTAP paper).

Works on one video: tracks (N, T, 2) xy pixels, masks (N, T), and dense forward/backward flows
(T-1, H, W, 2) with flow[..., 0] = dx and flow[..., 1] = dy. Transition t goes from frame t to
frame t+1. For every transition:

    xi    = f(F_{t->t+1}, x_t)                   forward flow at the track position
    zeta  = f(F_{t+1->t}, x_t + xi)              backward flow at the flow-warped position
    c_t   = ||xi + zeta|| < delta_cons           flow is reliable (both samples inside the image)
    dH    = x_{t+1} - x_t                        motion of the mesh-derived track
    L     = min(||dH||, ||xi||) + eps_norm
    e_t   = ||dH / L - xi / L|| > tau_dist       transition is erroneous

A transition exists only where the point is tracked at t and t+1; ``e`` and ``c`` are False where
it does not. Per track, R = sum(e * v_t * c) / (sum(v_t * c) + eps_ratio) over existing
transitions; the track is rejected iff R > tau_ratio, or (our addition, ``min_checked``) if fewer
than ``min_checked`` of its visible transitions have reliable flow, since then nothing confirmed
it. In kept tracks, transitions with e = 1 are invalid for training (with
``invalid_needs_reliable``, only those where c = 1 as well: where the flow is unreliable it
cannot say the mesh is wrong).
"""

from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ._checks import as_array, as_array_like
from .sampling import bilinear_sample

__all__ = ["FilterParams", "FilterResult", "TrackFlow", "filter_tracks", "sample_track_flows", "filter_track_flows",
           "training_visibility"]


class FilterParams(BaseModel):
    """Thresholds of the flow filter (defaults chosen on the synthetic benchmark, docs/label_quality.md)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    delta_cons: float = Field(1.0, gt=0, description="forward-backward consistency threshold, pixels")
    tau_dist: float = Field(1.0, gt=0, description="threshold on the normalised displacement difference")
    tau_ratio: float = Field(0.5, ge=0, le=1, description="largest share of erroneous transitions in a kept track")
    eps_norm: float = Field(0.5, gt=0, description="added to the shorter displacement length, pixels")
    eps_ratio: float = Field(1e-6, gt=0, description="stabiliser of the ratio R")
    min_checked: int = Field(1, ge=0, description="fewest visible transitions with reliable flow a kept track needs "
                                                  "(0: the paper's rule alone, which keeps a track the flow never "
                                                  "checked, e.g. on a garbage video, since R = 0 there)")
    invalid_needs_reliable: bool = Field(False, description="in kept tracks, drop a transition with e = 1 only where "
                                         "the flow is reliable (c = 1); False: the paper's rule, every e = 1 is dropped")


class FilterResult(NamedTuple):
    """Outcome of :func:`filter_tracks` (N tracks, T frames)."""

    reliable: np.ndarray  #: (N, T-1) bool, c: the flow at the point passes forward-backward check
    erroneous: np.ndarray  #: (N, T-1) bool, e: mesh motion disagrees with the flow
    ratio: np.ndarray  #: (N,) float64, R: share of erroneous visible, reliable transitions
    keep: np.ndarray  #: (N,) bool, R <= tau_ratio and at least ``min_checked`` checked transitions
    valid_transition: np.ndarray  #: (N, T-1) bool, existing transition of a kept track with e = 0
    exists: np.ndarray  #: (N, T-1) bool, tracked at t and t+1


class TrackFlow(NamedTuple):
    """What the filter reads of the dense flows: the flows sampled along the tracks (N tracks, T
    frames). It does not depend on the filter's settings, so it is computed once per tracks and
    flows (the pipeline caches it) and a filter re-run reads these instead of the dense flows."""

    forward: np.ndarray  #: (N, T-1, 2) float32 xi = F_{t->t+1}(x_t); 0 where the transition does not exist
    backward: np.ndarray  #: (N, T-1, 2) float32 zeta = F_{t+1->t}(x_t + xi); 0 where it does not exist
    inside: np.ndarray  #: (N, T-1) bool, both samples inside the image (False where it does not exist)


def _existing(tracks, tracked, dims: dict) -> tuple[np.ndarray, np.ndarray]:
    X = as_array(tracks, "tracks", "N,T,2", dims, dtype=np.float64)
    tracked = as_array(tracked, "tracked", "N,T", dims).astype(bool) & np.isfinite(X).all(axis=-1)
    return X, tracked[:, :-1] & tracked[:, 1:]


def sample_track_flows(tracks, tracked, flow_fwd, flow_bwd) -> TrackFlow:
    """Sample the forward flow at each track point and the backward flow at the point it warps to.

    Parameters
    ----------
    tracks : (N, T, 2) float pixel xy (values where ``tracked`` is False are ignored)
    tracked : (N, T) bool
    flow_fwd, flow_bwd : (T-1, H, W, 2) float, F_{t->t+1} and F_{t+1->t}; any array-like indexed
        ``flow[t]`` (read one frame pair at a time: a cache array is never loaded whole)

    Returns
    -------
    TrackFlow
    """
    dims: dict = {}
    X, exists = _existing(tracks, tracked, dims)
    N, T = dims["N"], dims["T"]
    dims["S"] = T - 1
    fwd = as_array_like(flow_fwd, "flow_fwd", "S,H,W,2", dims, dtype_kind="f")
    bwd = as_array_like(flow_bwd, "flow_bwd", "S,H,W,2", dims, dtype_kind="f")
    S = max(T - 1, 0)
    xi_all = np.zeros((N, S, 2), np.float32)
    zeta_all = np.zeros((N, S, 2), np.float32)
    inside = np.zeros((N, S), bool)
    for t in range(S):  # one frame pair at a time: bounded memory, vectorised over tracks
        rows = np.flatnonzero(exists[:, t])
        if rows.size == 0:
            continue
        x_t = X[rows, t]
        xi, inside_fwd = bilinear_sample(fwd[t], x_t)
        zeta, inside_bwd = bilinear_sample(bwd[t], x_t + xi)
        xi_all[rows, t], zeta_all[rows, t] = xi, zeta
        inside[rows, t] = inside_fwd & inside_bwd
    return TrackFlow(xi_all, zeta_all, inside)


def filter_track_flows(tracks, tracked, visible, samples: TrackFlow, params: FilterParams | None = None) -> FilterResult:
    """:func:`filter_tracks` on flows already sampled along the tracks (:func:`sample_track_flows`
    of the same ``tracks`` and ``tracked``); the same result."""
    params = params or FilterParams()
    dims: dict = {}
    X, exists = _existing(tracks, tracked, dims)
    visible = as_array(visible, "visible", "N,T", dims).astype(bool)
    dims["S"] = dims["T"] - 1
    xi = as_array(samples.forward, "samples.forward", "N,S,2", dims)
    zeta = as_array(samples.backward, "samples.backward", "N,S,2", dims)
    inside = as_array(samples.inside, "samples.inside", "N,S", dims).astype(bool)
    with np.errstate(invalid="ignore"):  # NaN positions where a transition does not exist
        consistent = np.linalg.norm(xi + zeta, axis=-1) < params.delta_cons
        reliable = exists & inside & consistent
        d_hmr = X[:, 1:] - X[:, :-1]
        length = np.minimum(np.linalg.norm(d_hmr, axis=-1), np.linalg.norm(xi, axis=-1)) + params.eps_norm
        erroneous = exists & (np.linalg.norm((d_hmr - xi) / length[..., None], axis=-1) > params.tau_dist)

    counted = exists & visible[:, :-1] & reliable
    checked = counted.sum(axis=1)
    ratio = (erroneous & counted).sum(axis=1) / (checked + params.eps_ratio)
    keep = (ratio <= params.tau_ratio) & (checked >= params.min_checked)
    dropped = erroneous & reliable if params.invalid_needs_reliable else erroneous
    valid = exists & keep[:, None] & ~dropped
    return FilterResult(reliable, erroneous, ratio, keep, valid, exists)


def filter_tracks(tracks, tracked, visible, flow_fwd, flow_bwd, params: FilterParams | None = None) -> FilterResult:
    """Flag erroneous transitions and reject unreliable tracks with optical flow.

    Parameters
    ----------
    tracks : (N, T, 2) float
        Pixel xy of every track; values where ``tracked`` is False are ignored (may be NaN).
    tracked : (N, T) bool
        The person (and so the point) has a mesh in frame t.
    visible : (N, T) bool
        Ray-casting visibility v.
    flow_fwd : (T-1, H, W, 2) float
        F_{t->t+1}; any array-like indexed ``flow[t]`` (a cache array is never loaded whole).
    flow_bwd : (T-1, H, W, 2) float
        F_{t+1->t}.
    params : FilterParams, optional

    Returns
    -------
    FilterResult
    """
    dims: dict = {}  # shape errors name the argument before any flow is read
    as_array(tracks, "tracks", "N,T,2", dims)
    as_array(tracked, "tracked", "N,T", dims)
    as_array(visible, "visible", "N,T", dims)
    return filter_track_flows(tracks, tracked, visible, sample_track_flows(tracks, tracked, flow_fwd, flow_bwd), params)


def training_visibility(result: FilterResult, tracked, visible) -> np.ndarray:
    """Per-frame label mask for the training export.

    A frame is labelled visible iff the point is tracked and ray-cast visible there, its track
    is kept, and no existing transition touching the frame (t-1 -> t or t -> t+1) is erroneous.

    Parameters
    ----------
    result : FilterResult
    tracked, visible : (N, T) bool

    Returns
    -------
    label_visible : (N, T) bool
    """
    tracked = np.asarray(tracked, bool)
    visible = np.asarray(visible, bool)
    bad = result.exists & result.keep[:, None] & ~result.valid_transition  # dropped transitions of kept tracks
    touched = np.zeros_like(visible)
    touched[:, :-1] |= bad
    touched[:, 1:] |= bad
    return tracked & visible & result.keep[:, None] & ~touched
