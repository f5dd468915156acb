"""Mesh recovery stage: per person track and frame, a posed body mesh in the camera frame.

Backends (``MeshRecoveryConfig.backend``):
- ``"fit"`` (default, offline, shipped models only): BlazePose people and landmarks
  (:mod:`.detect`), identity tracking (:mod:`.track`) with tracks cut at contacts and re-linked by
  appearance (:mod:`.reid`), crop re-runs for missed people
  (:mod:`.recall`), left/right labelling repaired per track (:mod:`.orientation`), then Anny
  fitted to each track (:mod:`.fit`).
- ``"precomputed"``: results of an HMR method in the schema of :mod:`.hmr_import` (SMPL needs
  ``smpl_model_path``; Anny parameters need nothing more).
- ``"oracle"``: the true meshes of a synthetic scene with HMR-like corruption
  (:func:`anthrotap.synth.oracle_meshes`), for benchmarks; pass the scene to :func:`recover_meshes`.
"""

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .._checks import as_frames
from ..body import BodyModel, load_body_model
from ..camera import Intrinsics
from .detect import DetectionConfig, Detections, detect_people
from ..errors import InputError
from .fit import BodyFit, FitConfig, explained_frames, fit_people
from .hmr_import import HmrResults, load_hmr_npz
from .landmarks import BLAZEPOSE_TO_FIT
from .orientation import OrientationConfig, repair_left_right
from .posed_vertices import PosedVertices
from .recall import RecallConfig, recover_missed
from .reid import ReidConfig, relink_tracks
from .silhouette import SilhouetteConfig, mask_pool, person_silhouettes
from ..synth.oracle import OracleConfig
from .track import PersonTracks, TrackingConfig, drop_short_tracks, drop_stray_ends, track_people

__all__ = ["MeshRecoveryConfig", "MeshSequence", "recover_meshes", "meshes_from_fit", "meshes_from_hmr",
           "meshes_from_oracle", "mesh_arrays", "meshes_from_arrays"]


class MeshRecoveryConfig(BaseModel):
    """Mesh recovery stage settings (one model per sub-step)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    backend: Literal["fit", "precomputed", "oracle"] = "fit"
    detection: DetectionConfig = DetectionConfig()
    tracking: TrackingConfig = TrackingConfig()
    reid: ReidConfig = ReidConfig()
    recall: RecallConfig = RecallConfig()
    orientation: OrientationConfig = OrientationConfig()
    silhouette: SilhouetteConfig = SilhouetteConfig()
    fitting: FitConfig = FitConfig()
    bridge_gaps: bool = Field(True, description="frames inside bridged gaps get the smoothed mesh and count as tracked")
    precomputed_path: Path | None = Field(None, description="schema .npz for the precomputed backend")
    smpl_model_path: Path | None = Field(None, description="converted SMPL .npz (precomputed SMPL results)")
    oracle: OracleConfig = Field(OracleConfig(), description="corruption of the oracle backend (synthetic scenes)")


@dataclass
class MeshSequence:
    """Meshes of P person tracks over T frames."""

    vertices: "np.ndarray | PosedVertices"  #: (P, T, V, 3) float32 camera frame, NaN where not tracked
    tracked: np.ndarray  #: (P, T) bool, a mesh exists and is trusted
    faces: np.ndarray  #: (F, 3) int64
    intrinsics: Intrinsics
    body_model: str  #: "anny" or "smpl"
    params: dict  #: arrays: body_pose (P,T,J,3), shape (P,S), global_orient (P,T,3), transl (P,T,3)
    observed: np.ndarray  #: (P, T) bool, the person was detected (fit) or listed (precomputed)
    flagged: np.ndarray  #: (P, T) bool, observed but the fit was rejected (see residuals)
    residual_px: np.ndarray  #: (P, T) float32 fit error of confident keypoints, NaN unknown
    stats: dict = field(default_factory=dict)

    @property
    def n_people(self) -> int:
        return int(self.tracked.shape[0])

    def people_per_frame(self) -> np.ndarray:
        """(T,) int people with a trusted mesh in each frame."""
        return self.tracked.sum(0)

    def sampling_mesh(self, anny_rest: np.ndarray) -> np.ndarray:
        """(V, 3) mesh to sample track vertices on: Anny's rest mesh, or for another body model
        its first posed mesh (``anny_rest`` when nobody is tracked)."""
        if self.body_model == "anny" or not self.tracked.any():
            return anny_rest
        p, t = np.argwhere(self.tracked)[0]
        return np.nan_to_num(np.asarray(self.vertices[p, t]))

    def overlay_points(self, n: int = 1500) -> np.ndarray:
        """(P, T, n, 2) pixel xy of n evenly picked vertices per person (for the mesh overlay)."""
        from ..camera import project
        from .posed_vertices import vertex_subset

        V = self.vertices.shape[2]
        pick = np.linspace(0, V - 1, min(n, V)).astype(np.int64)
        return project(vertex_subset(self.vertices, pick), self.intrinsics)[0]


def _pose_tracks(model, body_pose, shape, global_orient, transl, tracked) -> PosedVertices:
    """(P, T, V, 3) float32 camera-frame vertices where ``tracked`` (P, T), NaN elsewhere, posed
    on access a window of frames at a time (:class:`PosedVertices`).

    model: a :class:`BodyModel` or an SMPL model (both take pose, shape (1, S), orient, transl).
    """
    return PosedVertices(model, body_pose, shape, global_orient, transl, tracked)


def _body_model(kind: str, body: BodyModel | None, smpl_model_path, source: str):
    if kind != "smpl":
        return body or load_body_model()
    if smpl_model_path is None:
        raise InputError(f"{source}: SMPL meshes need smpl_model_path (a converted SMPL .npz)")
    from .smpl_model import load_smpl_model

    return load_smpl_model(str(smpl_model_path))


def meshes_from_fit(tracks: PersonTracks, fit: BodyFit, intrinsics: Intrinsics, body: BodyModel,
                    bridge_gaps: bool = True, stats: dict | None = None) -> MeshSequence:
    """Fitted parameters -> meshes; trusted frames are fitted observed frames, plus bridged gaps."""
    tracked = fit.fitted & (tracks.observed | (tracks.bridged if bridge_gaps else False))
    params = {"body_pose": fit.body_pose, "shape": fit.phenotype, "global_orient": fit.global_orient,
              "transl": fit.transl}
    verts = _pose_tracks(body, fit.body_pose, fit.phenotype, fit.global_orient, fit.transl, tracked)
    return MeshSequence(verts, tracked, body.faces, intrinsics, "anny", params,
                        tracks.observed.copy(), fit.flagged.copy(), fit.residual_px.copy(), dict(stats or {}))


def meshes_from_hmr(results: HmrResults, n_frames: int, frame_size_hw, smpl_model_path=None,
                    body: BodyModel | None = None) -> MeshSequence:
    """Precomputed results (schema) -> meshes in pixels of frames of size ``frame_size_hw``.

    Intrinsics are rescaled when the frames were decoded at another size than the results'.
    """
    source = getattr(results, "source", "<hmr results>")
    H, W = (int(v) for v in frame_size_hw)
    h0, w0 = (int(v) for v in results["image_size"])
    sx, sy = W / w0, H / h0
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise InputError(f"{source}: results are for {w0}x{h0} frames but the video is {W}x{H} (aspect differs)")
    fx, fy, cx, cy = results["intrinsics"]
    K = Intrinsics(fx=fx * sx, fy=fy * sy, cx=(cx + 0.5) * sx - 0.5, cy=(cy + 0.5) * sy - 0.5, width=W, height=H)
    if results["frame"].size and results["frame"].max() >= n_frames:
        raise InputError(f"{source}: frame {int(results['frame'].max())} is past the video's {n_frames} frames")
    ids = np.unique(results["person"])
    P = len(ids)
    p_of = np.searchsorted(ids, results["person"])
    t_of = results["frame"]
    tracked = np.zeros((P, n_frames), bool)
    tracked[p_of, t_of] = True
    J = results["body_pose"].shape[1]
    body_pose = np.zeros((P, n_frames, J, 3), np.float32)
    go = np.zeros((P, n_frames, 3), np.float32)
    tr = np.zeros((P, n_frames, 3), np.float32)
    body_pose[p_of, t_of], go[p_of, t_of], tr[p_of, t_of] = results["body_pose"], results["global_orient"], results["transl"]
    shape = np.stack([np.median(results["betas"][p_of == p], 0) for p in range(P)]) if P else np.zeros((0, 10), np.float32)
    model = _body_model(str(results["body_model"]), body, smpl_model_path, source)
    faces = model.faces
    verts = _pose_tracks(model, body_pose, shape, go, tr, tracked)
    params = {"body_pose": body_pose, "shape": shape.astype(np.float32), "global_orient": go, "transl": tr}
    return MeshSequence(verts, tracked, faces, K, str(results["body_model"]), params, tracked.copy(),
                        np.zeros_like(tracked), np.full(tracked.shape, np.nan, np.float32),
                        {"person_ids": ids.tolist()})


def meshes_from_oracle(scene, body: BodyModel, oracle_config: OracleConfig | None = None) -> MeshSequence:
    """The oracle source of a synthetic scene as a :class:`MeshSequence`."""
    from ..synth.oracle import oracle_meshes

    oracle = oracle_meshes(scene, body, oracle_config)
    verts = np.where(oracle.tracked[:, :, None, None], oracle.vertices, np.nan).astype(np.float32)
    params = {"body_pose": scene.body_pose, "shape": scene.phenotype, "global_orient": scene.global_orient,
              "transl": scene.transl}
    return MeshSequence(verts, oracle.tracked.copy(), scene.faces, scene.intrinsics, "anny", params,
                        oracle.tracked.copy(), np.zeros_like(oracle.tracked), np.full(oracle.tracked.shape, np.nan, np.float32),
                        {"burst_frames": int(oracle.burst.sum())})


def recover_meshes(frames, fps: float, config: MeshRecoveryConfig | None = None, intrinsics: Intrinsics | None = None,
                   body: BodyModel | None = None, detections: Detections | None = None, scene=None) -> MeshSequence:
    """Run the configured backend on decoded frames.

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 RGB
    fps : frame rate
    intrinsics : camera of ``frames``; default :meth:`Intrinsics.default` (unknown camera)
    detections : reuse detections computed before (fit backend)
    scene : the synthetic scene (oracle backend)
    """
    config = config or MeshRecoveryConfig()
    frames = as_frames(frames)  # a cache array stays on disk: read frame by frame
    T, H, W = (int(v) for v in frames.shape[:3])
    if config.backend == "oracle":
        if scene is None:
            raise InputError("mesh recovery: backend 'oracle' works on synthetic scenes only (pass scene=)")
        return meshes_from_oracle(scene, body or load_body_model(), config.oracle)
    if config.backend == "precomputed":
        if config.precomputed_path is None:
            raise InputError("mesh recovery: backend 'precomputed' needs precomputed_path")
        return meshes_from_hmr(load_hmr_npz(config.precomputed_path), T, (H, W), config.smpl_model_path, body)
    K = intrinsics or Intrinsics.default(W, H)
    body = body or load_body_model()
    # every detection run keeps its people's segmentation masks for the silhouette term
    masks = mask_pool(config.silhouette) if config.silhouette.enabled and detections is None else None
    det = detections if detections is not None else detect_people(frames, fps, config.detection, masks)
    if masks is None and detections is not None and config.silhouette.enabled:
        masks = detections.masks  # None: the silhouettes re-run the crops
    # short tracks are dropped only after crop re-runs: a person found by the tile search every
    # few frames becomes a full track once the crops fill in the frames between
    tracks = track_people(det, config.tracking.model_copy(update={"min_track_frames": 2}))
    tracks, stray = drop_stray_ends(tracks, config.tracking.stray_growth, max_gap=config.tracking.max_gap)
    tracks, recall_stats = recover_missed(frames, tracks, config.detection, config.recall, masks)
    tracks, reid_stats = relink_tracks(frames, tracks, config.reid, config.recall.max_gap)
    tracks = drop_short_tracks(tracks, config.tracking.min_track_frames, config.tracking.min_height_px)
    tracks, orientation_stats = repair_left_right(tracks, config.orientation)
    silhouettes = person_silhouettes(frames, tracks, config.detection, config.silhouette, masks) \
        if config.silhouette.enabled else None
    sel = BLAZEPOSE_TO_FIT
    fit = fit_people(tracks.keypoints[:, :, sel], tracks.confidence[:, :, sel], tracks.world[:, :, sel],
                     tracks.observed, tracks.span if config.bridge_gaps else tracks.observed, K, body,
                     config.fitting.at_rate(fps), silhouettes, config.silhouette)
    # tracks no body explains: not people (foliage, a trunk, beside someone); a track partly so
    # keeps its runs the body explains
    keep = explained_frames(fit, tracks.observed, tracks.span, config.fitting.max_track_residual,
                            config.fitting.explained_run_frames)
    cut = (tracks.span & ~keep).any(-1)  # (P,) tracks that lose frames
    unexplained = cut & ~keep.any(-1)
    partly = int((cut & ~unexplained).sum())
    if cut.any():
        tracks = PersonTracks(tracks.keypoints, tracks.confidence, tracks.world, tracks.observed & keep,
                              tracks.bridged & keep)
        fit = replace(fit, fitted=fit.fitted & keep, flagged=fit.flagged & keep,
                      residual_px=np.where(keep, fit.residual_px, np.nan),
                      relative_residual=np.where(keep, fit.relative_residual, np.nan))
    if unexplained.any():
        tracks = tracks.select(~unexplained)
        fit = BodyFit(**{f.name: getattr(fit, f.name)[~unexplained] for f in fields(BodyFit)})
    stats = {"detected_per_frame": det.count.tolist(), "stray_ends_dropped": stray, "reid": reid_stats,
             "recall": recall_stats,
             "orientation": orientation_stats, "unexplained_tracks": int(unexplained.sum()),
             "partly_unexplained_tracks": partly,
             "flagged_frames": int(fit.flagged.sum()), "fitted_frames": int(fit.fitted.sum()),
             "silhouette_frames": int(silhouettes.ok.sum()) if silhouettes is not None else 0}
    return meshes_from_fit(tracks, fit, K, body, config.bridge_gaps, stats)


def mesh_arrays(meshes: MeshSequence) -> tuple[dict, dict]:
    """A MeshSequence as (arrays, attrs) for storage, without the vertices (recomputed by
    :func:`meshes_from_arrays`: a body-model forward pass is far cheaper than storing them)."""
    arrays = {f"param_{k}": np.asarray(v) for k, v in meshes.params.items()}
    arrays.update(tracked=meshes.tracked, observed=meshes.observed, flagged=meshes.flagged,
                  residual_px=meshes.residual_px)
    attrs = {"body_model": meshes.body_model, "intrinsics": meshes.intrinsics.model_dump(), "stats": meshes.stats}
    return arrays, attrs


def meshes_from_arrays(arrays: dict, attrs: dict, body: BodyModel | None = None, smpl_model_path=None) -> MeshSequence:
    """Inverse of :func:`mesh_arrays` (vertices posed again from the stored parameters)."""
    params = {k[len("param_"):]: v for k, v in arrays.items() if k.startswith("param_")}
    tracked = np.asarray(arrays["tracked"], bool)
    model = _body_model(attrs["body_model"], body, smpl_model_path, "stored meshes")
    verts = _pose_tracks(model, params["body_pose"], params["shape"], params["global_orient"], params["transl"],
                         tracked)
    return MeshSequence(verts, tracked, model.faces, Intrinsics(**attrs["intrinsics"]), attrs["body_model"], params,
                        np.asarray(arrays["observed"], bool), np.asarray(arrays["flagged"], bool),
                        np.asarray(arrays["residual_px"], np.float32), dict(attrs.get("stats", {})))
