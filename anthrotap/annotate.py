"""Every stage's settings (`AnnotateConfig`) and one real video end to end in process, without
Prefect or the cache (library use; the CLI and the deployment run the `annotate` flow instead).

decode -> mesh recovery -> projection -> visibility -> flow -> filtering -> metrics -> export.
Writes the outputs of :func:`anthrotap.export.export_video_labels`, a mesh overlay
(``meshes/<name>.mp4``: projected mesh points per person) and ``summary/<name>.json``.
"""

import json
import logging
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict

from .body import load_body_model
from .export import ExportConfig, _staged, export_video_labels, safe_name, write_mesh_overlay_video
from .filtering import FilterParams
from .flow import FlowConfig
from .mesh import MeshRecoveryConfig, recover_meshes
from .metrics import trajectory_complexity, trajectory_diversity
from .pipeline import TrackConfig, VisibilityConfig, annotate_meshes, sample_track_vertices
from .video import DecodeConfig, read_frames

__all__ = ["AnnotateConfig", "annotate_video"]

log = logging.getLogger(__name__)


class AnnotateConfig(BaseModel):
    """Every stage's settings for one video."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    decode: DecodeConfig = DecodeConfig(max_side=640)
    mesh_recovery: MeshRecoveryConfig = MeshRecoveryConfig()
    tracks: TrackConfig = TrackConfig()
    visibility: VisibilityConfig = VisibilityConfig()
    flow: FlowConfig = FlowConfig()
    filtering: FilterParams = FilterParams()
    export: ExportConfig = ExportConfig()


def annotate_video(path, out_root, config: AnnotateConfig | None = None, name: str | None = None) -> dict:
    """Annotate the video file or frame folder ``path``; return the summary (also written as JSON)."""
    config = config or AnnotateConfig()
    path, out_root = Path(path), Path(out_root)
    name = safe_name(name or path.stem)
    seconds: dict = {}

    def timed(stage, fn, *args, **kwargs):
        start = time.perf_counter()
        result = fn(*args, **kwargs)
        seconds[stage] = round(time.perf_counter() - start, 3)
        log.info("%s: %s took %.2f s", name, stage, seconds[stage])
        return result

    frames, fps = timed("decode", read_frames, path, config.decode)
    body = load_body_model()
    meshes = timed("mesh_recovery", recover_meshes, frames, fps, config.mesh_recovery, body=body)
    vertex_ids = sample_track_vertices(meshes.sampling_mesh(body.rest_vertices), config.tracks)
    annotation = timed("annotate", annotate_meshes, meshes.vertices, meshes.tracked, meshes.faces, meshes.intrinsics,
                       vertex_ids, frames=frames, visibility=config.visibility, flow=config.flow,
                       filtering=config.filtering)
    tracks = annotation.projected.tracks
    label_visible = annotation.label_visible
    projected = annotation.projected
    outputs = timed("export", export_video_labels, out_root, name, frames, fps, tracks, label_visible, config.export,
                    person=projected.person, vertex=projected.vertex, body_model=meshes.body_model)
    if meshes.n_people:
        outputs["mesh_overlay"] = str(timed("mesh_overlay", write_mesh_overlay_video, out_root / "meshes" / f"{name}.mp4",
                                            frames, meshes.overlay_points(), meshes.tracked, fps))
    H, W = frames.shape[1:3]
    observed = meshes.observed
    summary = {
        "video": str(path), "name": name, "frames": int(frames.shape[0]), "fps": float(fps), "size_hw": [H, W],
        "body_model": meshes.body_model, "people": meshes.n_people,
        "people_per_frame": meshes.people_per_frame().tolist(),
        "frames_with_mesh_per_person": meshes.tracked.sum(1).tolist(),
        "observed_frames_per_person": observed.sum(1).tolist(),
        "flagged_frames": int(meshes.flagged.sum()),
        "fit_residual_px_median": float(np.nanmedian(meshes.residual_px)) if np.isfinite(meshes.residual_px).any() else None,
        "tracks": int(tracks.shape[0]), "tracks_kept": int(annotation.filtered.keep.sum()),
        "trainable": bool(frames.shape[0] >= config.export.min_training_frames),
        "complexity": float(trajectory_complexity(tracks, label_visible, (H, W))),
        "diversity": float(trajectory_diversity(tracks, label_visible, (H, W))),
        "mesh_recovery_stats": meshes.stats, "seconds": seconds, "outputs": outputs,
        "config": json.loads(config.model_dump_json()),
    }
    summary_path = out_root / "summary" / f"{name}.json"
    with _staged(summary_path) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    outputs["summary"] = str(summary_path)
    return summary
