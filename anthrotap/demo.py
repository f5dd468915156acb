"""The bundled default job: render a small synthetic scene and annotate it end to end.

Until the Prefect deployment exists this is the main job of the README: it exercises every
stage (mesh recovery, projection, ray casting, DIS flow, filtering, metrics, export) and scores
the labels against the scene's exact ground truth. Mesh recovery is the oracle (true meshes with
HMR-like errors) by default, or the real default backend (``backend="fit"``: the scene is then
rendered in the detector-friendly ``person`` style and people are detected and fitted).
"""

import json
import logging
import time
from pathlib import Path

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .body import load_body_model
from .export import ExportConfig, export_video_labels
from .filtering import FilterParams
from .flow import FlowConfig, compute_flows
from .pipeline import TrackConfig, VisibilityConfig, annotate_meshes, sample_track_vertices
from .mesh import MeshRecoveryConfig, recover_meshes
from .synth import OracleConfig, SceneConfig, generate_scene, render_scene
from .synth.evaluate import align_people, ground_truth_tracks, label_quality

__all__ = ["DemoConfig", "run_synthetic_demo"]

log = logging.getLogger(__name__)


class DemoConfig(BaseModel):
    """Settings of the synthetic demo job (one model per stage)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scene: SceneConfig = SceneConfig(n_people=2, n_frames=48, width=480, height=270, n_occluders=1, seed=0)
    backend: Literal["oracle", "fit"] = "oracle"
    oracle: OracleConfig = OracleConfig()
    tracks: TrackConfig = TrackConfig(vertices_per_person=300)
    visibility: VisibilityConfig = VisibilityConfig()
    flow: FlowConfig = FlowConfig()
    filtering: FilterParams = FilterParams()
    # a short scene scored against its ground truth, not training data: labels at any length
    export: ExportConfig = Field(default_factory=lambda: ExportConfig(tapvid_pickle=True, min_training_frames=0))


def run_synthetic_demo(out_dir, config: DemoConfig | None = None, name: str = "synthetic_demo") -> dict:
    """Render, annotate and export one synthetic scene; returns the summary written to
    ``<out_dir>/summary/<name>.json``."""
    config = config or DemoConfig()
    out_dir = Path(out_dir)
    seconds: dict = {}

    def timed(stage, fn, *args, **kwargs):
        start = time.perf_counter()
        value = fn(*args, **kwargs)
        seconds[stage] = round(time.perf_counter() - start, 3)
        log.info("%s: %.2f s", stage, seconds[stage])
        return value

    body = timed("body_model", load_body_model)
    scene = timed("scene", generate_scene, config.scene, body)
    frames = timed("render", render_scene, scene, body.rest_vertices,
                   style="texture" if config.backend == "oracle" else "person")
    recovery = MeshRecoveryConfig(backend=config.backend, oracle=config.oracle)
    meshes = timed(f"mesh_recovery_{config.backend}", recover_meshes, frames, config.scene.fps, recovery,
                   intrinsics=scene.intrinsics, body=body, scene=scene)
    vertices, tracked, _ = align_people(meshes.vertices, meshes.tracked, scene)
    ids = sample_track_vertices(body.rest_vertices, config.tracks)
    flows = timed("flow", compute_flows, frames, config.flow)
    annotation = timed("projection_visibility_filtering", annotate_meshes, vertices, tracked,
                       scene.faces, scene.intrinsics, ids, flows=flows, visibility=config.visibility,
                       filtering=config.filtering)
    size_hw = (config.scene.height, config.scene.width)
    truth = timed("ground_truth", ground_truth_tracks, scene, ids)
    quality = label_quality(annotation, truth, size_hw)
    outputs = timed("export", export_video_labels, out_dir, name, frames, config.scene.fps,
                    annotation.projected.tracks, annotation.label_visible, config.export)
    summary = {
        "name": name,
        "frames": int(frames.shape[0]),
        "size_hw": list(size_hw),
        "people": config.scene.n_people,
        "tracks": int(annotation.projected.tracks.shape[0]),
        "tracks_kept": int(annotation.filtered.keep.sum()),
        "complexity": quality["after"]["complexity"],
        "diversity": quality["after"]["diversity"],
        "label_quality": quality,
        "seconds": seconds,
        "outputs": outputs,
        "config": json.loads(config.model_dump_json()),
    }
    path = out_dir / "summary" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary, indent=2, allow_nan=True))
    summary["outputs"]["summary"] = str(path)
    return summary
