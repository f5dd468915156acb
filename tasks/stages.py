"""One Prefect task per stage: decode, mesh recovery, projection, visibility, flow, filtering,
metrics, export. Each is a thin wrapper: key -> cache hit, or read inputs, call :mod:`anthrotap`,
write the result."""

import os
import uuid

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE

from anthrotap.annotate import AnnotateConfig
from anthrotap.export import export_video_labels, safe_name, write_mesh_overlay_video
from anthrotap.filtering import filter_tracks, training_visibility
from anthrotap.flow import FLOW_STORAGE_STEP, iter_flows
from anthrotap.mesh_recovery import mesh_arrays, meshes_from_arrays, recover_meshes
from anthrotap.metrics import trajectory_complexity, trajectory_diversity
from anthrotap.pipeline import project_tracks, sample_track_vertices, visibility_sequence
from anthrotap.sources import VideoSource
from anthrotap.video import DecodeConfig, stream_frames

from .plan import stage_config, stage_inputs
from .refs import StageRef
from .runner import open_input, run_stage

__all__ = ["decode", "mesh_recovery", "projection", "visibility", "optical_flow", "filtering", "metrics", "export"]

_TASK = dict(cache_policy=NO_CACHE, retries=0)


def _keys(stage: str, refs: dict, config: AnnotateConfig) -> dict:
    return stage_inputs(stage, {name: ref.key for name, ref in refs.items()}, config, None)


def _run(cache_root, stage, config: AnnotateConfig, refs: dict, compute, force, streaming: bool = False) -> StageRef:
    return run_stage(cache_root, stage, stage_config(stage, config), _keys(stage, refs, config), compute, force,
                     streaming)


def _frames(cache, ref: StageRef):
    """The decoded frames, read from the cache chunk by chunk as a stage goes through them."""
    entry = open_input(cache, ref)
    return entry.lazy("frames"), float(entry.attrs["fps"])


def _meshes(cache, ref: StageRef, config: AnnotateConfig):
    entry = open_input(cache, ref)
    return meshes_from_arrays(entry.arrays(), entry.attrs, smpl_model_path=config.mesh_recovery.smpl_model_path)


def _written_from(path, key: str) -> bool:
    """True if ``path`` exists and its ``.key`` sidecar names ``key`` (the entries it was made from)."""
    from pathlib import Path

    side = Path(str(path) + ".key")
    return Path(path).is_file() and side.is_file() and side.read_text() == key


def _mark_written(path, key: str) -> None:
    from pathlib import Path

    side = Path(str(path) + ".key")
    tmp = side.with_name(f"{side.name}.part-{os.getpid()}-{uuid.uuid4().hex[:8]}")  # unique per writer
    tmp.write_text(key)
    tmp.replace(side)


def _nanmedian(a) -> float | None:
    a = np.asarray(a, float)
    return float(np.nanmedian(a)) if np.isfinite(a).any() else None


@task(name="decode", **_TASK)
def decode(cache_root: str, source: VideoSource, config: DecodeConfig, force: bool = False) -> StageRef:
    def compute(cache, out):
        frames, fps = stream_frames(source.decode_input, config)
        for frame in frames:  # one frame in memory at a time
            out.append("frames", frame[None])
        out.attrs.update(fps=source.fps or fps, source=source.name)

    # the root key is the content hash: what the video is, not where it lies
    cfg = AnnotateConfig(decode=config)
    return run_stage(cache_root, "decode", stage_config("decode", cfg, source), stage_inputs("decode", {}, cfg, source),
                     compute, force, streaming=True)


@task(name="mesh_recovery", **_TASK)
def mesh_recovery(cache_root: str, decoded: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    rec = config.mesh_recovery

    def compute(cache):
        frames, fps = _frames(cache, decoded)
        return mesh_arrays(recover_meshes(frames, fps, rec))

    return _run(cache_root, "mesh_recovery", config, {"decode": decoded}, compute, force)


@task(name="projection", **_TASK)
def projection(cache_root: str, meshes: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    def compute(cache):
        from anthrotap.body import load_body_model

        m = _meshes(cache, meshes, config)
        ids = sample_track_vertices(m.sampling_mesh(load_body_model().rest_vertices), config.tracks)
        p = project_tracks(m.vertices, m.tracked, ids, m.intrinsics)
        return {"tracks": p.tracks, "tracked": p.tracked, "in_view": p.in_view, "person": p.person,
                "vertex": p.vertex, "vertex_ids": ids}, {}

    return _run(cache_root, "projection", config, {"mesh_recovery": meshes}, compute, force)


@task(name="visibility", **_TASK)
def visibility(cache_root: str, meshes: StageRef, projected: StageRef, config: AnnotateConfig,
               force: bool = False) -> StageRef:
    def compute(cache):
        m = _meshes(cache, meshes, config)
        p = open_input(cache, projected)
        vis = visibility_sequence(m.vertices, m.tracked, m.faces, p.array("vertex_ids"), config.visibility)
        return {"visible": vis & p.array("in_view")}, {}

    return _run(cache_root, "visibility", config, {"mesh_recovery": meshes, "projection": projected}, compute, force)


@task(name="flow", **_TASK)
def optical_flow(cache_root: str, decoded: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    def compute(cache, out):
        frames, _ = _frames(cache, decoded)
        H, W = frames.shape[1:3]
        empty = np.zeros((0, H, W, 2), np.float16)
        out.append("forward", empty)  # a one-frame video has no pairs: empty arrays
        out.append("backward", empty)
        # 1/64 px float16: far under the flow's own error, ~10x smaller on disk (docs/orchestration.md)
        for fwd, bwd in iter_flows(frames, config.flow, quantised=True):  # pair by pair to disk
            out.append("forward", fwd[None])
            out.append("backward", bwd[None])
        out.attrs["step_px"] = FLOW_STORAGE_STEP

    return _run(cache_root, "flow", config, {"decode": decoded}, compute, force, streaming=True)


@task(name="filtering", **_TASK)
def filtering(cache_root: str, projected: StageRef, visible: StageRef, flows: StageRef, config: AnnotateConfig,
              force: bool = False) -> StageRef:
    def compute(cache):
        p, v, f = (open_input(cache, r) for r in (projected, visible, flows))
        vis = v.array("visible")
        result = filter_tracks(p.array("tracks"), p.array("tracked"), vis, f.lazy("forward"),  # float16, pair by pair
                               f.lazy("backward"), config.filtering)
        label = training_visibility(result, p.array("tracked"), vis)
        return {"reliable": result.reliable, "erroneous": result.erroneous, "ratio": result.ratio,
                "keep": result.keep, "valid_transition": result.valid_transition, "label_visible": label}, {}

    return _run(cache_root, "filtering", config, {"projection": projected, "visibility": visible, "flow": flows},
                compute, force)


@task(name="metrics", **_TASK)
def metrics(cache_root: str, decoded: StageRef, meshes: StageRef, projected: StageRef, filtered: StageRef,
            force: bool = False) -> StageRef:
    def compute(cache):
        d, m, p, f = (open_input(cache, r) for r in (decoded, meshes, projected, filtered))
        H, W = d.group["frames"].shape[1:3]
        tracks, label = p.array("tracks"), f.array("label_visible")
        tracked = m.array("tracked")
        attrs = {"frames": int(tracked.shape[1]), "size_hw": [int(H), int(W)], "people": int(tracked.shape[0]),
                 "people_per_frame": tracked.sum(0).tolist(), "tracks": int(tracks.shape[0]),
                 "tracks_kept": int(f.array("keep").sum()),
                 "complexity": float(trajectory_complexity(tracks, label, (H, W))),
                 "diversity": float(trajectory_diversity(tracks, label, (H, W))),
                 "flagged_frames": int(m.array("flagged").sum()),
                 "frames_with_mesh_per_person": tracked.sum(1).tolist(),
                 "fit_residual_px_median": _nanmedian(m.array("residual_px")),
                 "body_model": m.attrs["body_model"]}
        return {}, attrs

    return _run(cache_root, "metrics", AnnotateConfig(), {"decode": decoded, "mesh_recovery": meshes,
                                                       "projection": projected, "filtering": filtered}, compute, force)


@task(name="export", **_TASK)
def export(cache_root: str, source: VideoSource, output_root: str, decoded: StageRef, meshes: StageRef,
           projected: StageRef, filtered: StageRef, measured: StageRef, config: AnnotateConfig,
           force: bool = False) -> StageRef:
    from pathlib import Path

    name = safe_name(source.name.replace("/", "__"))

    out = Path(output_root)
    video_rel = f"videos/{name}.mp4"
    mesh_video = out / "meshes" / f"{name}.mp4"

    def compute(cache):
        frames, fps = _frames(cache, decoded)
        p, f = open_input(cache, projected), open_input(cache, filtered)
        # the video and the mesh overlay depend on decode / mesh recovery only: a filter-only
        # re-run keeps them when their sidecar says they came from the same entries
        reuse_video = _written_from(out / video_rel, decoded.key)
        outputs = export_video_labels(output_root, name, frames, fps, p.array("tracks"), f.array("label_visible"),
                                      config.export, video_relpath=video_rel if reuse_video else None)
        _mark_written(out / video_rel, decoded.key)
        m_entry = open_input(cache, meshes)
        if m_entry.array("tracked").any():
            if not _written_from(mesh_video, meshes.key + decoded.key):
                m = _meshes(cache, meshes, config)
                write_mesh_overlay_video(mesh_video, frames, m.overlay_points(), m.tracked, fps)
                _mark_written(mesh_video, meshes.key + decoded.key)
            outputs["mesh_overlay"] = str(mesh_video)
        return {}, {"outputs": outputs, "name": name}

    # the output folder is part of the key: exporting elsewhere writes the files there
    refs = {"decode": decoded, "mesh_recovery": meshes, "projection": projected, "filtering": filtered,
            "metrics": measured}
    args = ("export", stage_config("export", config, source, output_root), _keys("export", refs, config), compute)
    ref = run_stage(cache_root, *args, force=force)
    if ref.hit:  # the entry says it was written; if files were removed since, write them again
        from storage import StageCache

        outputs = StageCache(cache_root).open("export", ref.key).attrs["outputs"]
        if not all(Path(v).exists() for k, v in outputs.items() if k != "tracks_exported"):
            ref = run_stage(cache_root, *args, force=True)
    return ref
