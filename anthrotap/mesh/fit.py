"""Fit the body model to tracked 2D keypoints and metric 3D landmarks (one shape per person).

For every person track p: one phenotype (the paper's beta_p) for the whole track, and per frame
a body pose, a global orientation and a translation in the camera frame, such that the model's
regressed keypoints (:class:`~anthrotap.mesh.keypoints.KeypointModel`) agree with the detector.
Those keypoints are Anny's COCO regressor's; ``keypoint_offsets`` can move named ones to where
BlazePose puts its landmarks on a body (its hips sit ~2.5 cm higher, its ears further in, its
foot_index behind the big-toe tip; measured on renders, ``bench/keypoint_offsets.py``).

Loss, per frame (residuals relative to the person's height in the image, so small and large
people weigh alike):
- 2D: confidence-weighted Huber of the reprojection error (per cent of the box height);
- 3D: confidence-weighted Huber of root-relative keypoints against the detector's metric world
  landmarks (cm); this fixes the body size, hence the depth (the size-distance ambiguity);
- pose prior: Gaussian per bone with a per-bone standard deviation (soft joint limits);
- temporal smoothness: squared second differences of translation, pose and orientation between
  consecutive frames of a track (gap frames without detections are filled by it); its weights
  hold at ``smoothing_fps`` and scale with the square of the frame rate (``FitConfig.at_rate``);
- shape prior: Gaussian around the mean phenotype (an average-height prior).
Initialisation: weak-perspective fit of the world landmarks to the 2D keypoints (depth and root
position) and Kabsch alignment of the rest keypoints to them (orientation); where a frame has no
world landmarks (a 2D-only detector), the upright rest keypoints stand in for them, turned to
face the way the 2D shoulders say (depth then rests on the mean body size). Two starts per
frame for the orientation (the Kabsch one and the same turned 180 degrees about the body axis)
are optimised per frame; the better one seeds the joint fit of the whole track.
"""

import math
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
import roma
import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .._checks import as_array
from ..body import BodyModel, load_body_model
from .keypoints import KeypointModel
from ..camera import Intrinsics
from .landmarks import BLAZEPOSE_OFFSETS_M, FIT_NAMES

__all__ = ["FitConfig", "BodyFit", "fit_people", "unexplained_tracks", "explained_frames", "POSE_STD"]


#: Standard deviation (rad) of the pose prior per optimised bone; other bones stay at rest.
POSE_STD = {
    **{b: 0.12 for b in ("spine01", "spine02", "spine03", "spine04", "spine05", "neck01", "neck02", "neck03", "head")},
    **{f"{b}.{s}": v for s in "LR" for b, v in (
        ("clavicle", 0.1), ("shoulder01", 0.2), ("upperarm01", 0.5), ("upperarm02", 0.2), ("lowerarm01", 0.5),
        ("lowerarm02", 0.2), ("wrist", 0.2), ("pelvis", 0.05), ("upperleg01", 0.35), ("upperleg02", 0.15),
        ("lowerleg01", 0.35), ("lowerleg02", 0.1), ("foot", 0.2))},
}
_HIPS = (FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip"))
_SHOULDERS = (FIT_NAMES.index("left_shoulder"), FIT_NAMES.index("right_shoulder"))


class FitConfig(BaseModel):
    """Body-model fitting stage settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    iterations: int = Field(120, ge=0, description="Adam steps of the joint fit of whole tracks")
    start_iterations: int = Field(20, ge=0, description="Adam steps per orientation start (per frame)")
    learning_rate: float = Field(0.04, gt=0)
    huber_2d: float = Field(2.0, gt=0, description="Huber threshold, per cent of box height")
    huber_3d_cm: float = Field(4.0, gt=0)
    weight_3d: float = Field(
        0.03, ge=0, description="weight of the world-landmark term (per cm, Huber huber_3d_cm) against the 2D term. "
        "BlazePose's world landmarks are a few cm off at the hips but 8-38 cm at the limbs on renders, so a heavy "
        "term pulls the limbs, and the vertices, off the body in the image. Against 0.3 (the default before "
        "2026-12-22): real four cameras 0.643 over 4,588 labels -> 0.653 over 5,329; renders delta_avg up on 11 of "
        "12 scene rows, mean 0.710 -> 0.737 (docs/mesh_recovery.md, '2026-12-22, world landmarks')",
        examples=[0.3, 0.0])
    weight_pose_prior: float = Field(0.5, ge=0)
    weight_shape_prior: float = Field(2.0, ge=0)
    weight_smooth_transl: float = Field(2.0, ge=0, description="per cm^2 of second difference")
    weight_smooth_pose: float = Field(200.0, ge=0, description="per rad^2 of second difference")
    smoothing_fps: float | None = Field(
        30.0, gt=0, description="the frame rate at which weight_smooth_pose and weight_smooth_transl hold: at "
        "another rate both are scaled by (fps / smoothing_fps)^2 (the same motion has smaller second differences "
        "per frame at a higher rate: 60 fps gets 4x, Let's Dance's 10 fps 1/9). None: the same weights at every "
        "rate (the default before 2026-12-18). Against None: real 60 fps cameras 0.643 over 3,411 labels -> "
        "0.643 over 4,579; 10 fps renders delta_avg up on 18 of 18 scene seeds (mean +0.019) at a median 9% "
        "fewer points (docs/mesh_recovery.md, '2026-12-18, evening')", examples=[None, 60.0])
    fit_shape: bool = True
    shape_iterations: int = Field(10, ge=0, description="the shape is optimised in the first steps only, then frozen")
    min_keypoints: int = Field(6, ge=1, description="frames with fewer confident keypoints are flagged")
    min_confidence: float = Field(0.5, ge=0, le=1, description="confident keypoint threshold (counts, residuals)")
    max_residual: float = Field(0.08, gt=0, description="flag frames whose mean error exceeds this share of the box height")
    max_track_residual: float | None = Field(
        0.05, gt=0, description="a track whose median relative residual over its observed frames exceeds this is "
        "dropped (not a body: landmarks on foliage, a trunk, beside a person), but for the runs a body explains "
        "(explained_run_frames); None keeps every track. "
        "Tracks of rendered and real people measure 0.012-0.035, tracks on things 0.058-0.215 (docs/mesh_recovery.md, "
        "'2026-12-18, tracks no body explains')", examples=[None, 0.08])
    explained_run_frames: int | None = Field(10, ge=1, description=(
        "a track over max_track_residual keeps its runs between gaps (observed frames with no unobserved frame "
        "among them) of at least this many observed frames whose own median is within max_track_residual: a "
        "person's track joined to landmarks strewn over the person in front keeps the person's run; None drops "
        "such a track as a whole"))
    batch_people: int = Field(8, ge=1, description="tracks optimised together")
    keypoint_offsets: tuple[str, ...] = Field(
        (), description="keypoints fitted where BlazePose puts them on a body rather than where Anny's COCO regressor "
        "does: each named keypoint moved by its landmarks.BLAZEPOSE_OFFSETS_M offset (measured on renders, "
        "bench/keypoint_offsets.py). Off by default: all of them helped the renders and cost the real four cameras "
        "(docs/mesh_recovery.md, '2026-12-17, night')", examples=[("left_hip", "right_hip"), tuple(BLAZEPOSE_OFFSETS_M)])

    def at_rate(self, fps: float) -> "FitConfig":
        """These settings for frames at ``fps``: ``weight_smooth_pose`` and ``weight_smooth_transl``
        scaled by ``(fps / smoothing_fps)^2`` when ``smoothing_fps`` is set, else unchanged."""
        if self.smoothing_fps is None or fps == self.smoothing_fps:
            return self
        factor = (fps / self.smoothing_fps) ** 2
        return self.model_copy(update={"weight_smooth_pose": self.weight_smooth_pose * factor,
                                       "weight_smooth_transl": self.weight_smooth_transl * factor})

    @field_validator("keypoint_offsets")
    @classmethod
    def _known_offsets(cls, names):
        unknown = sorted(set(names) - set(BLAZEPOSE_OFFSETS_M))
        if unknown:
            raise ValueError(f"no BlazePose offset for {unknown}; known: {sorted(BLAZEPOSE_OFFSETS_M)}")
        return tuple(names)


@dataclass
class BodyFit:
    """Fitted body-model parameters per person track and frame (P tracks, T frames)."""

    body_pose: np.ndarray  #: (P, T, J, 3) float32 axis-angle (0 where not fitted)
    phenotype: np.ndarray  #: (P, 6) float32 in [0, 1], constant per track
    global_orient: np.ndarray  #: (P, T, 3) float32 axis-angle, camera frame
    transl: np.ndarray  #: (P, T, 3) float32 metres, camera frame
    fitted: np.ndarray  #: (P, T) bool, parameters are valid and the fit is good
    flagged: np.ndarray  #: (P, T) bool, fitted frame rejected (too few keypoints or large residual)
    residual_px: np.ndarray  #: (P, T) float32 mean 2D error of confident keypoints (NaN where unobserved)
    relative_residual: np.ndarray  #: (P, T) float32 residual_px / box height


def unexplained_tracks(fit: BodyFit, observed, max_residual: float | None) -> np.ndarray:
    """(P,) bool: the tracks no body explains, i.e. whose median ``relative_residual`` over their
    observed frames (P, T) exceeds ``max_residual`` (None: none). A track without a residual
    (no confident keypoints) is not one of them."""
    observed = np.asarray(observed, bool)
    out = np.zeros(observed.shape[0], bool)
    if max_residual is None:
        return out
    for p in range(observed.shape[0]):
        r = fit.relative_residual[p][observed[p]]
        r = r[np.isfinite(r)]
        out[p] = len(r) > 0 and float(np.median(r)) > max_residual
    return out


def explained_frames(fit: BodyFit, observed, span, max_residual: float | None,
                     min_run: int | None = None) -> np.ndarray:
    """(P, T) bool: the frames of ``span`` (P, T) to keep after the unexplained-track test.

    A track within ``max_residual`` (:func:`unexplained_tracks`) keeps its whole span. One over it
    keeps, with ``min_run``, each of its runs of consecutive observed frames (``observed`` (P, T))
    that holds at least ``min_run`` frames and whose own median ``relative_residual`` is within
    ``max_residual``; the rest of it (other runs, the gaps) is dropped. Without ``min_run`` it is
    dropped whole. A track left with no frame is one no body explains."""
    observed, span = np.asarray(observed, bool), np.asarray(span, bool)
    keep = span.copy()
    for p in np.flatnonzero(unexplained_tracks(fit, observed, max_residual)):
        keep[p] = False
        if min_run is None:
            continue
        frames = np.flatnonzero(observed[p])
        for run in np.split(frames, np.flatnonzero(np.diff(frames) > 1) + 1):
            r = fit.relative_residual[p, run]
            r = r[np.isfinite(r)]
            if len(run) >= min_run and len(r) and float(np.median(r)) <= max_residual:
                keep[p, run] = True
    return keep


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum w ||R src - dst||^2 (points already centred). (K,3),(K,3),(K,) -> (3,3)."""
    H = (src * w[:, None]).T @ dst
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


def _initial_pose(kp2d, conf, world, ok, rest_kp, K: Intrinsics, min_conf):
    """Per observed frame: rotation (3,3) and root translation from a weak-perspective fit.

    kp2d (K,2), conf (K,), world (K,3) hip-centred metres, rest_kp (K,3) hip-centred rest keypoints.
    A frame without world landmarks (a detector that gives 2D keypoints only) starts from the rest
    pose, upright, turned to face the way the 2D shoulders (or hips) say; the fit's second start
    turned 180 degrees covers the other way.
    """
    has_world = np.isfinite(world).all(-1)
    use = ok & (conf >= min_conf) & has_world
    if use.sum() < 3:
        use = ok & has_world
    R = None
    if use.sum() < 3:
        use = ok & (conf >= min_conf)
        if use.sum() < 3:
            use = ok.copy()
        if use.sum() < 2:
            return np.eye(3), np.full(3, np.nan)
        R = np.eye(3)
        for left, right in (_SHOULDERS, _HIPS):
            if use[left] and use[right]:
                if np.sign(kp2d[left, 0] - kp2d[right, 0]) != np.sign(rest_kp[left, 0] - rest_kp[right, 0]):
                    R = _rot_y(math.pi)
                break
        world = rest_kp @ R.T
    w = np.maximum(conf[use], 1e-3)
    Wxy, x = world[use, :2], kp2d[use]
    mw, mx = (Wxy * w[:, None]).sum(0) / w.sum(), (x * w[:, None]).sum(0) / w.sum()
    var = (w[:, None] * (Wxy - mw) ** 2).sum()
    scale = (w[:, None] * (Wxy - mw) * (x - mx)).sum() / max(var, 1e-9)
    scale = max(scale, 1e-3)
    hip_px = mx - scale * mw  # image position of the world origin (hip centre)
    f = (K.fx + K.fy) / 2
    z = f / scale
    hip = np.array([(hip_px[0] - K.cx) * z / K.fx, (hip_px[1] - K.cy) * z / K.fy, z])
    if R is None:
        R = _kabsch(rest_kp[use], world[use], w)
    return R, hip


def fit_people(keypoints, confidence, world, observed, span, intrinsics: Intrinsics,
               body: BodyModel | None = None, config: FitConfig | None = None, silhouettes=None,
               silhouette_config=None) -> BodyFit:
    """Fit the body model to every person track.

    Parameters
    ----------
    keypoints : (P, T, K, 2) float pixel xy of :data:`~anthrotap.mesh.landmarks.FIT_NAMES` (NaN unobserved)
    confidence : (P, T, K) float in [0, 1]
    world : (P, T, K, 3) float metric hip-centred landmarks, camera axes (NaN where unknown)
    observed : (P, T) bool frames with a detection
    span : (P, T) bool frames to fit (observed plus bridged gaps)
    intrinsics : camera of the frames the keypoints are in
    silhouettes : :class:`~anthrotap.mesh.silhouette.Silhouettes` of the tracks (optional): the
        projected mesh is pulled into each mask and the mask onto the mesh (whole-track fit)
    silhouette_config : :class:`~anthrotap.mesh.silhouette.SilhouetteConfig` (weight, vertices)

    Returns
    -------
    BodyFit
    """
    config = config or FitConfig()
    body = body or load_body_model()
    kp = as_array(keypoints, "keypoints", "P,T,K,2")
    P, T, Kn, _ = kp.shape
    conf = as_array(confidence, "confidence", "P,T,K", dims={"P": P, "T": T, "K": Kn})
    wl = as_array(world, "world", "P,T,K,3", dims={"P": P, "T": T, "K": Kn})
    observed = as_array(observed, "observed", "P,T", dims={"P": P, "T": T}, dtype=bool)
    span = as_array(span, "span", "P,T", dims={"P": P, "T": T}, dtype=bool) | observed
    active = [body.bone_index(b) for b in POSE_STD]  # the pruned chain: only these bones are posed
    offsets = {n: BLAZEPOSE_OFFSETS_M[n] for n in config.keypoint_offsets}
    model = KeypointModel(body, active_bones=active, offsets=offsets)
    sil = None
    if silhouettes is not None and silhouettes.ok.any() and (silhouette_config is None or silhouette_config.enabled):
        from .silhouette import SilhouetteConfig

        sil_cfg = silhouette_config or SilhouetteConfig()
        ids = _silhouette_vertices(body, sil_cfg.vertices)
        sil = (silhouettes, sil_cfg, KeypointModel.for_vertices(body, ids, active_bones=active))
    J = body.n_bones
    out = BodyFit(np.zeros((P, T, J, 3), np.float32), np.full((P, 6), 0.5, np.float32),
                  np.zeros((P, T, 3), np.float32), np.zeros((P, T, 3), np.float32), np.zeros((P, T), bool),
                  np.zeros((P, T), bool), np.full((P, T), np.nan, np.float32), np.full((P, T), np.nan, np.float32))
    for start in range(0, P, config.batch_people):
        people = list(range(start, min(P, start + config.batch_people)))
        if span[people].any():
            _fit_batch(out, people, kp, conf, wl, observed, span, intrinsics, body, model, config, sil)
    return out


def _silhouette_vertices(body, n: int) -> np.ndarray:
    from ..body import farthest_point_sampling

    return np.asarray(farthest_point_sampling(body.rest_vertices, n), np.int64)


class _SilhouetteTerms(NamedTuple):
    """What the silhouette loss needs for the n fitted rows with a usable mask."""

    dt: torch.Tensor  #: (n, 1, S, S) distance to the mask, frame px (0 inside)
    squares: torch.Tensor  #: (n, 3) crop square left, top, size (frame px)
    points: torch.Tensor  #: (n, M, 2) mask outline points, frame px
    valid: torch.Tensor  #: (n, M) bool
    rows: torch.Tensor  #: (n,) row indices into the batch
    height: torch.Tensor  #: (n,) box height, px
    vmodel: KeypointModel  #: the vertex subset's fast path
    config: object  #: SilhouetteConfig


def _silhouette_terms(sil, rp, rt, height) -> "_SilhouetteTerms | None":
    """The silhouette terms of the batch rows (person rp, frame t); None when no row has a mask."""
    silhouettes, cfg, vmodel = sil
    S = silhouettes.mask.shape[-1]
    ok = silhouettes.ok[rp, rt] & ((silhouettes.mask[rp, rt] >= 0.5).sum((-1, -2)) >= 16)  # masks with a body in them
    ok &= np.isfinite(silhouettes.box[rp, rt]).all(-1)
    rows = np.flatnonzero(ok)
    if not len(rows):
        return None
    rng = np.random.default_rng(0)
    dts, squares, pts, valid = [], [], [], []
    for i in rows:
        m = silhouettes.mask[rp[i], rt[i]]
        x0, y0, x1, _ = silhouettes.box[rp[i], rt[i]]
        size = float(x1 - x0)
        inside = m >= 0.5
        dt = np.minimum(cv2.distanceTransform((~inside).astype(np.uint8), cv2.DIST_L2, 3), 2.0 * S) * (size / S)
        dts.append(dt)
        squares.append((x0, y0, size))
        # outline pixels: the body's outline must reach them (interior pixels would pull the
        # sparse vertices towards cell centroids, a bias)
        edge = inside & ~cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        yx = np.argwhere(edge)
        pick = yx[rng.choice(len(yx), min(cfg.mask_points, len(yx)), replace=False)] if len(yx) else np.zeros((0, 2))
        xy = np.stack([x0 + (pick[:, 1] + 0.5) * size / S - 0.5, y0 + (pick[:, 0] + 0.5) * size / S - 0.5], -1)
        full = np.zeros((cfg.mask_points, 2)); filled = np.zeros(cfg.mask_points, bool)
        full[:len(xy)], filled[:len(xy)] = xy, True
        pts.append(full); valid.append(filled)
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    return _SilhouetteTerms(t(np.stack(dts))[:, None], t(squares), t(np.stack(pts)), t(np.stack(valid)),
                            torch.as_tensor(rows), t(height[rows]), vmodel, cfg)


def _silhouette_loss(terms, bones_posed, coeffs_v, shape_index, transl, R, Kt, huber: float, cache: dict) -> torch.Tensor:
    """Silhouette loss summed over the rows with masks (per cent of the box height, Huber): projected
    vertices outside the mask (distance to it) + mask outline points farther from the nearest
    projected vertex than the vertices' own spacing.

    bones_posed : the batch's :meth:`KeypointModel.bone_transforms` (shared with the keypoints)
    coeffs_v, shape_index : the vertex subset's per-track coefficients (S, V, J', 4) and each masked row's track
    cache : a dict kept across the steps of one fit: the vertices' spacing is measured on the
        first call and every 10th after it (it follows the body's image size, which barely moves
        between steps)
    """
    dt, squares, pts, valid, rows, h, vmodel, cfg = terms  # a _SilhouetteTerms
    verts = vmodel.points(bones_posed[rows], coeffs_v, transl=transl[rows], global_rotation=R[rows], shape_index=shape_index)
    z = verts[..., 2].clamp(min=1e-3)
    xy = torch.stack([Kt[0] * verts[..., 0] / z + Kt[2], Kt[1] * verts[..., 1] / z + Kt[3]], -1)  # (n, Vs, 2)
    # grid_sample's CPU backward writes out of bounds for NaN coordinates (a segfault): keep the
    # grid finite and near the crop whatever the parameters do
    grid = ((xy - squares[:, None, :2] + 0.5) / squares[:, None, 2:3] * 2 - 1)
    grid = torch.nan_to_num(grid, nan=0.0, posinf=1.5, neginf=-1.5).clamp(-1.5, 1.5)
    outside = F.grid_sample(dt, grid[:, None], mode="bilinear", padding_mode="border", align_corners=False)[:, 0, 0]
    out_term = _huber(outside / h[:, None] * 100, huber).mean(-1)
    with torch.no_grad():
        # the nearest projected vertex of each outline point: min's gradient flows to it alone, so
        # only those distances are differentiated
        nearest = torch.cdist(pts, torch.nan_to_num(xy)).argmin(-1)  # (n, M)
        calls = cache.get("calls", 0)
        if calls % 10 == 0:  # no penalty within the vertices' own spacing (they are a sparse sample)
            pair = ((xy[:, :, None] - xy[:, None]) ** 2).sum(-1).sqrt() + torch.eye(xy.shape[1]) * 1e9
            cache["spacing"] = torch.nan_to_num(pair.min(-1).values.median(-1).values, nan=0.0)
        cache["calls"] = calls + 1
        spacing = cache["spacing"]
    closest = torch.gather(xy, 1, nearest[..., None].expand(-1, -1, 2))  # (n, M, 2)
    d = ((pts - closest) ** 2).sum(-1).add(1e-6).sqrt()  # smooth at 0 (the norm's gradient is NaN there)
    gap = (d - spacing[:, None]).clamp(min=0)
    cover = _huber(gap / h[:, None] * 100, huber)
    cover_term = (cover * valid).sum(-1) / valid.sum(-1).clamp(min=1)
    return 10.0 * cfg.weight * (out_term + cover_term).sum()


def _fit_batch(out: BodyFit, people, kp, conf, wl, observed, span, K: Intrinsics, body, model, config: FitConfig,
               sil=None):
    torch.manual_seed(0)
    J = body.n_bones
    bones = list(model.active_bones)  # the pruned chain's bones, in POSE_STD order
    std = torch.tensor(list(POSE_STD.values()), dtype=torch.float32)
    rows = [(p, t) for p in people for t in np.flatnonzero(span[p])]
    B = len(rows)
    rp = np.array([p for p, _ in rows])
    rt = np.array([t for _, t in rows])
    track = np.searchsorted(np.array(people), rp)  # 0..len(people)-1
    x2d = np.nan_to_num(kp[rp, rt]).astype(np.float32)
    c2d = np.where(observed[rp, rt][:, None] & np.isfinite(kp[rp, rt]).all(-1), conf[rp, rt], 0).astype(np.float32)
    w3d = np.nan_to_num(wl[rp, rt]).astype(np.float32)
    has_world = np.isfinite(wl[rp, rt]).all(-1)  # (B, K)
    c3d = np.where(has_world, c2d, 0).astype(np.float32)
    w3d = w3d - w3d[:, list(_HIPS)].mean(1, keepdims=True)
    height = _box_height(x2d, c2d)
    # rest keypoints of the mean shape, hip-centred
    with torch.no_grad():
        coeffs0, rbp0 = model.shape_coefficients(torch.full((1, 6), 0.5))
        rest = model.keypoints(torch.zeros(1, len(bones), 3), coeffs0, rbp0)[0].numpy()
    rest_hip = rest[list(_HIPS)].mean(0)
    rest_c = rest - rest_hip
    # initial orientation and root position per row (observed), interpolated in gaps
    R0 = np.tile(np.eye(3), (B, 1, 1))
    hip0 = np.full((B, 3), np.nan)
    for i in range(B):
        if c2d[i].max() > 0:
            known = np.where(has_world[i, :, None], w3d[i], np.nan)  # NaN: no world landmark
            R0[i], hip0[i] = _initial_pose(x2d[i], c2d[i], known, c2d[i] > 0, rest_c, K, config.min_confidence)
    for p in people:
        sel = np.flatnonzero(rp == p)
        good = sel[np.isfinite(hip0[sel]).all(-1)]
        if len(good) == 0:
            hip0[sel] = [0, 0, 5.0]
            continue
        for d in range(3):
            hip0[sel, d] = np.interp(rt[sel], rt[good], hip0[good, d])
        for i in sel:
            if not np.isfinite(hip0[i]).all() or c2d[i].max() == 0:
                R0[i] = R0[good[np.argmin(np.abs(rt[good] - rt[i]))]]
    flip = _rot_y(math.pi)
    t = lambda a: torch.as_tensor(np.asarray(a, np.float32))
    x2d_t, c2d_t, w3d_t, c3d_t, h_t = t(x2d), t(c2d), t(w3d), t(c3d), t(height)
    Kt = t([K.fx, K.fy, K.cx, K.cy])

    def data_loss(kp3, rows_idx):
        proj = torch.stack([Kt[0] * kp3[..., 0] / kp3[..., 2].clamp(min=1e-3) + Kt[2],
                            Kt[1] * kp3[..., 1] / kp3[..., 2].clamp(min=1e-3) + Kt[3]], -1)
        r2 = (proj - x2d_t[rows_idx]).norm(dim=-1) / h_t[rows_idx, None] * 100
        l2 = (_huber(r2, config.huber_2d) * c2d_t[rows_idx]).sum(-1)
        rel = kp3 - kp3[:, list(_HIPS)].mean(1, keepdim=True)
        r3 = (rel - w3d_t[rows_idx]).norm(dim=-1) * 100
        l3 = (_huber(r3, config.huber_3d_cm) * c3d_t[rows_idx]).sum(-1)
        return l2 + config.weight_3d * l3

    def transl_of(R, hip):  # root translation putting the rest hip centre at `hip`
        return hip - torch.einsum("bij,j->bi", R, t(rest_hip))

    # --- stage 1: two orientation starts per row, fitted independently (mean shape)
    idx2 = np.concatenate([np.arange(B), np.arange(B)])
    R_start = torch.cat([t(R0), t(R0 @ flip)])
    pose = torch.zeros(2 * B, len(bones), 3, requires_grad=True)
    delta = torch.zeros(2 * B, 3, requires_grad=True)
    hip = t(np.concatenate([hip0, hip0])).clone().requires_grad_(True)
    opt = torch.optim.Adam([pose, delta, hip], lr=config.learning_rate)
    def start_loss():
        R = _exp(delta) @ R_start
        kp3 = model.keypoints(pose, coeffs0, rbp0, transl=transl_of(R, hip), global_rotation=R)
        return data_loss(kp3, idx2) + config.weight_pose_prior * ((pose / std[:, None]) ** 2).sum((1, 2))

    for _ in range(config.start_iterations):
        opt.zero_grad()
        start_loss().sum().backward()
        opt.step()
    with torch.no_grad():
        loss = start_loss().reshape(2, B)
        pick = (loss[1] < loss[0]).numpy()
        sel = np.where(pick, np.arange(B) + B, np.arange(B))
        R_init = (_exp(delta) @ R_start)[sel].detach()
        pose_init, hip_init = pose[sel].detach(), hip[sel].detach()
    # --- stage 2: whole tracks jointly, shape per track, temporal smoothness
    n_tracks = len(people)
    pose = pose_init.clone().requires_grad_(True)
    delta = torch.zeros(B, 3, requires_grad=True)
    hip = hip_init.clone().requires_grad_(True)
    shape_logit = torch.zeros(n_tracks, 6, requires_grad=config.fit_shape)
    params = [pose, delta, hip] + ([shape_logit] if config.fit_shape else [])
    opt = torch.optim.Adam(params, lr=config.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(config.iterations, 1), eta_min=config.learning_rate * 0.05)
    triples = _consecutive_triples(rp, rt)
    track_t = torch.as_tensor(track)
    sil_terms = _silhouette_terms(sil, rp, rt, height) if sil is not None else None
    sil_cache: dict = {}
    coeffs_v = None
    all_rows = np.arange(B)
    for it in range(config.iterations):
        opt.zero_grad()
        if it <= config.shape_iterations or not config.fit_shape:
            phen = torch.sigmoid(shape_logit)
            rest = model.rest_model(phen)  # one rest mesh per shape for both point sets
            coeffs, rbp = model.shape_coefficients(phen, rest)
            if sil_terms is not None:  # (the shape is fitted before the silhouette term starts)
                coeffs_v = sil_terms.vmodel.shape_coefficients(phen, rest)[0]
            if it == config.shape_iterations:  # shape frozen from here on: no more rest-model gradients
                shape_logit.requires_grad_(False)
                phen, coeffs, rbp = phen.detach(), coeffs.detach(), rbp.detach()
                coeffs_v = coeffs_v.detach() if coeffs_v is not None else None
        R = _exp(delta) @ R_init
        transl = transl_of(R, hip)
        # index_select, not rbp[track_t]: its gradient is summed by index_add in a fixed order, where
        # indexing's (index_put's parallel accumulate) adds frames in racing order on several threads
        bones_posed = model.bone_transforms(pose, rbp.index_select(0, track_t))
        kp3 = model.points(bones_posed, coeffs, transl=transl, global_rotation=R, shape_index=track_t)
        loss = data_loss(kp3, all_rows).sum()
        if sil_terms is not None and it >= sil_terms.config.start * config.iterations:
            loss = loss + _silhouette_loss(sil_terms, bones_posed, coeffs_v, track_t[sil_terms.rows], transl, R, Kt,
                                           config.huber_2d, sil_cache)
        loss = loss + config.weight_pose_prior * ((pose / std[:, None]) ** 2).sum()
        loss = loss + config.weight_shape_prior * (((phen - 0.5) / 0.25) ** 2).sum()
        if len(triples):
            a, b, c = (torch.as_tensor(triples[:, k]) for k in range(3))
            acc = lambda x: x[a] - 2 * x[b] + x[c]
            loss = loss + config.weight_smooth_transl * (acc(transl * 100) ** 2).sum()
            loss = loss + config.weight_smooth_pose * ((acc(pose) ** 2).sum() + (acc(R) ** 2).sum())
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        phen = torch.sigmoid(shape_logit)
        coeffs, rbp = model.shape_coefficients(phen)
        R = _exp(delta) @ R_init
        transl = transl_of(R, hip)
        full = _full_pose(pose, bones, J)
        kp3 = model.keypoints(pose, coeffs, rbp.index_select(0, track_t), transl=transl, global_rotation=R,
                               shape_index=track_t).numpy()
        orient = _log(R).numpy()
    proj = np.stack([K.fx * kp3[..., 0] / kp3[..., 2] + K.cx, K.fy * kp3[..., 1] / kp3[..., 2] + K.cy], -1)
    confident = c2d >= config.min_confidence
    err = np.linalg.norm(proj - x2d, axis=-1)
    n_conf = confident.sum(-1)
    with np.errstate(all="ignore"):
        residual = np.where(n_conf > 0, (err * confident).sum(-1) / n_conf, np.nan)
    relative = residual / height
    is_obs = observed[rp, rt]
    bad = is_obs & ((n_conf < config.min_keypoints) | ~(relative <= config.max_residual) | (kp3[..., 2] <= 0).any(-1))
    out.body_pose[rp, rt] = full.numpy()
    out.global_orient[rp, rt] = orient
    out.transl[rp, rt] = transl.numpy()
    out.phenotype[people] = phen.numpy()
    out.residual_px[rp, rt] = np.where(is_obs, residual, np.nan)
    out.relative_residual[rp, rt] = np.where(is_obs, relative, np.nan)
    out.flagged[rp, rt] = bad
    out.fitted[rp, rt] = ~bad & (kp3[..., 2] > 0).all(-1)


def _box_height(x2d, c2d) -> np.ndarray:
    """(B,) height of the box of the keypoints with confidence > 0 (at least 20 px)."""
    y = np.where(c2d > 0, x2d[..., 1], np.nan)
    with warnings.catch_warnings():  # rows without keypoints give NaN, replaced below
        warnings.simplefilter("ignore", RuntimeWarning)
        h = np.nanmax(y, -1) - np.nanmin(y, -1)
    return np.maximum(np.nan_to_num(h, nan=20.0), 20.0).astype(np.float32)


def _huber(r: torch.Tensor, delta: float) -> torch.Tensor:
    return torch.where(r < delta, 0.5 * r ** 2, delta * (r - 0.5 * delta))


def _full_pose(sub_pose: torch.Tensor, bones: list[int], J: int) -> torch.Tensor:
    full = torch.zeros(sub_pose.shape[0], J, 3, dtype=sub_pose.dtype)
    full[:, bones] = sub_pose
    return full


def _exp(rotvec: torch.Tensor) -> torch.Tensor:
    return roma.rotvec_to_rotmat(rotvec)


def _log(R: torch.Tensor) -> torch.Tensor:
    return roma.rotmat_to_rotvec(R)


def _consecutive_triples(rp: np.ndarray, rt: np.ndarray) -> np.ndarray:
    """(M, 3) row indices (i-1, i, i+1) of three consecutive frames of one track."""
    i = np.arange(1, len(rp) - 1)
    ok = (rp[i - 1] == rp[i]) & (rp[i + 1] == rp[i]) & (rt[i] - rt[i - 1] == 1) & (rt[i + 1] - rt[i] == 1)
    i = i[ok]
    return np.stack([i - 1, i, i + 1], 1) if len(i) else np.zeros((0, 3), np.int64)
