"""What each stage computes from its cached inputs, one function per stage (no Prefect).

``tasks.stages`` wraps each in a Prefect task that keys it and commits its result; the code
fingerprint in a stage's key is taken from the function here of the same name, the helpers it
calls and the ``anthrotap`` modules they import (:data:`tasks.plan.STAGE_CODE`). Each function
takes the cache, the references of its input stages (``refs``, by stage name) and the settings;
it returns ``(arrays, attrs)``, or writes into ``out`` (an :class:`storage.EntryWriter`) for the
stages that stream (decode, flow).
"""

import json
import os
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from anthrotap.export import (export_video_labels, output_stem, select_trainable_tracks, write_mesh_overlay_video)
from anthrotap.filtering import TrackFlow, filter_track_flows, sample_track_flows, training_visibility
from anthrotap.flow import FLOW_STORAGE_STEP, iter_flows
from anthrotap.mesh import mesh_arrays, meshes_from_arrays, recover_meshes
from anthrotap.metrics import trajectory_complexity_per_track, trajectory_diversity
from anthrotap.pipeline import project_tracks, sample_track_vertices, visibility_sequence
from anthrotap.video import stream_frames

from storage.keys import file_digest

from .runner import open_input

__all__ = ["decode", "mesh_recovery", "projection", "visibility", "flow", "flow_samples", "filtering", "metrics", "export",
           "OUTPUT_FILE_KEYS"]

#: Keys of an export's ``outputs`` that name files (each is checked against its checksum on a hit).
OUTPUT_FILE_KEYS = ("video", "labels", "overlay", "tapvid", "mesh_overlay")


def _frames(cache, ref):
    """The decoded frames, read from the cache chunk by chunk as a stage goes through them."""
    entry = open_input(cache, ref)
    return entry.lazy("frames"), float(entry.attrs["fps"])


def _meshes(cache, ref, config):
    entry = open_input(cache, ref)
    return meshes_from_arrays(entry.arrays(), entry.attrs, smpl_model_path=config.mesh_recovery.smpl_model_path)


def _nanmedian(a) -> float | None:
    a = np.asarray(a, float)
    return float(np.nanmedian(a)) if np.isfinite(a).any() else None


def decode(cache, out, refs, config, source) -> None:
    frames, fps = stream_frames(source.decode_input, config.decode)
    for frame in frames:  # one frame in memory at a time
        out.append("frames", frame[None])
    out.attrs.update(fps=source.fps or fps, source=source.name)


def mesh_recovery(cache, refs, config):
    frames, fps = _frames(cache, refs["decode"])
    return mesh_arrays(recover_meshes(frames, fps, config.mesh_recovery))


def projection(cache, refs, config):
    from anthrotap.body import load_body_model

    m = _meshes(cache, refs["mesh_recovery"], config)
    ids = sample_track_vertices(m.sampling_mesh(load_body_model().rest_vertices), config.tracks)
    p = project_tracks(m.vertices, m.tracked, ids, m.intrinsics)
    return {"tracks": p.tracks, "tracked": p.tracked, "in_view": p.in_view, "person": p.person,
            "vertex": p.vertex, "vertex_ids": ids}, {"body_model": m.body_model}


def visibility(cache, refs, config):
    m = _meshes(cache, refs["mesh_recovery"], config)
    p = open_input(cache, refs["projection"])
    vis = visibility_sequence(m.vertices, m.tracked, m.faces, p.array("vertex_ids"), config.visibility)
    return {"visible": vis & p.array("in_view")}, {}


def flow(cache, out, refs, config) -> None:
    frames, _ = _frames(cache, refs["decode"])
    H, W = frames.shape[1:3]
    empty = np.zeros((0, H, W, 2), np.float16)
    out.append("forward", empty)  # a one-frame video has no pairs: empty arrays
    out.append("backward", empty)
    # 1/64 px float16: far under the flow's own error, ~10x smaller on disk (docs/orchestration.md)
    for fwd, bwd in iter_flows(frames, config.flow, quantised=True):  # pair by pair to disk
        out.append("forward", fwd[None])
        out.append("backward", bwd[None])
    out.attrs["step_px"] = FLOW_STORAGE_STEP


def flow_samples(cache, refs, config):
    p, f = (open_input(cache, refs[s]) for s in ("projection", "flow"))
    samples = sample_track_flows(p.array("tracks"), p.array("tracked"), f.lazy("forward"),  # float16, pair by pair
                                 f.lazy("backward"))
    return {"forward": samples.forward, "backward": samples.backward, "inside": samples.inside}, {}


def filtering(cache, refs, config):
    p, v, s = (open_input(cache, refs[x]) for x in ("projection", "visibility", "flow_samples"))
    vis = v.array("visible")
    samples = TrackFlow(s.array("forward"), s.array("backward"), s.array("inside"))
    result = filter_track_flows(p.array("tracks"), p.array("tracked"), vis, samples, config.filtering)
    label = training_visibility(result, p.array("tracked"), vis)
    return {"reliable": result.reliable, "erroneous": result.erroneous, "ratio": result.ratio,
            "keep": result.keep, "valid_transition": result.valid_transition, "label_visible": label}, {}


def _trainable(frames: int, config) -> bool:
    """Whether a video of ``frames`` frames gets a label file (metrics reports it, export obeys it)."""
    return frames >= config.export.min_training_frames


#: Bins of the exported-track length histogram (labelled-visible frames per track).
TRACK_LENGTH_BINS = (4, 8, 16, 32, 64, 128, 256, 512, 1 << 30)


def metrics(cache, refs, config):
    d, m, p, f = (open_input(cache, refs[s]) for s in ("decode", "mesh_recovery", "projection", "filtering"))
    T, H, W = (int(v) for v in d.group["frames"].shape[:3])
    tracks, label = p.array("tracks"), f.array("label_visible")
    exported = select_trainable_tracks(label, config.export.min_visible_frames)
    tracks, label = tracks[exported], label[exported]
    per_track = trajectory_complexity_per_track(tracks, label, (H, W))
    has_segment = np.isfinite(per_track)
    tracked = m.array("tracked")
    lengths = label.sum(1)
    minimum = config.export.min_training_frames
    trainable = _trainable(T, config)
    return {}, {
        "frames": T, "size_hw": [H, W], "people": int(tracked.shape[0]), "people_per_frame": tracked.sum(0).tolist(),
        "tracks": int(p.group["tracks"].shape[0]), "tracks_kept": int(f.array("keep").sum()),
        "tracks_exported": int(exported.sum()), "labelled_points": int(lengths.sum()),
        # the paper's C averages over trajectories with a visible segment of >= 4 frames: their count weighs it
        "complexity": float(per_track[has_segment].mean()) if has_segment.any() else float("nan"),
        "complexity_tracks": int(has_segment.sum()),
        "diversity": float(trajectory_diversity(tracks, label, (H, W))),
        "track_length_histogram": {"bins": list(TRACK_LENGTH_BINS),
                                   "counts": np.histogram(lengths, bins=TRACK_LENGTH_BINS)[0].tolist()},
        "trainable": bool(trainable),
        "not_trainable_reason": None if trainable else (
            f"{T} frames < min_training_frames {minimum} (the AnthroTAP loader samples 48-frame windows at dilation "
            f"2 = 95 frames)"),
        "flagged_frames": int(m.array("flagged").sum()),
        "frames_with_mesh_per_person": tracked.sum(1).tolist(),
        "fit_residual_px_median": _nanmedian(m.array("residual_px")),
        "body_model": m.attrs["body_model"],
    }


# ---------------------------------------------------------------- export and its files


def _sidecar(path) -> Path:
    return Path(str(path) + ".key")


def _written_from(path, key: str) -> str | None:
    """The file's sha256 if ``path`` exists, its sidecar names ``key`` (the entries it was made
    from) and the file's checksum is the one recorded when it was written; None otherwise."""
    path = Path(path)
    try:
        side = json.loads(_sidecar(path).read_text())
    except (OSError, ValueError):
        return None
    if not (path.is_file() and isinstance(side, dict) and side.get("from") == key):
        return None
    digest = file_digest(path)
    return digest if side.get("sha256") == digest else None


def _mark_written(path, key: str) -> str:
    """Record that ``path`` was made from ``key``; returns the file's sha256."""
    side = _sidecar(path)
    digest = file_digest(path)
    tmp = side.with_name(f"{side.name}.part-{os.getpid()}-{uuid.uuid4().hex[:8]}")  # unique per writer
    tmp.write_text(json.dumps({"from": key, "sha256": digest}))
    tmp.replace(side)
    return digest


def export(cache, refs, config, source, output_root):
    from storage.outputs import is_url, output_dir, publish

    name = output_stem(source.name)
    out = output_dir(output_root)  # the root, or for a URL this machine's mirror of it (published below)
    decoded, meshes = refs["decode"], refs["mesh_recovery"]
    video_rel = f"videos/{name}.mp4"
    mesh_video = out / "meshes" / f"{name}.mp4"
    frames, fps = _frames(cache, decoded)
    p, f = open_input(cache, refs["projection"]), open_input(cache, refs["filtering"])
    mesh_entry = open_input(cache, meshes)
    # the video and the mesh overlay depend on decode / mesh recovery only: a filter-only
    # re-run keeps them when their sidecar says they came from the same entries (and match it)
    # (each file is hashed once per export: the checksums of the kept files serve the entry too)
    digests = {"video": _written_from(out / video_rel, decoded.key)}
    reuse_video = digests["video"] is not None
    anyone = bool(mesh_entry.array("tracked").any())
    if anyone:
        digests["mesh_overlay"] = _written_from(mesh_video, meshes.key + decoded.key)
    redraw = anyone and digests["mesh_overlay"] is None

    def draw_meshes():
        m = _meshes(cache, meshes, config)
        own_frames, _ = _frames(cache, decoded)  # a reader of its own: the two threads read apart
        write_mesh_overlay_video(mesh_video, own_frames, m.overlay_points(), m.tracked, fps)

    # the mesh overlay (posing, drawing, encoding) beside the other files: each encoder keeps one
    # core; leaving the block waits for it on every path
    with ThreadPoolExecutor(1, thread_name_prefix="anthrotap-mesh-overlay") as pool:
        drawing = pool.submit(draw_meshes) if redraw else None
        outputs = export_video_labels(out, name, frames, fps, p.array("tracks"), f.array("label_visible"),
                                      config.export, video_relpath=video_rel if reuse_video else None,
                                      person=p.array("person"), vertex=p.array("vertex"),
                                      body_model=mesh_entry.attrs["body_model"],
                                      labels=_trainable(frames.shape[0], config))
    if drawing is not None:
        drawing.result()  # its failure fails the video
        digests["mesh_overlay"] = _mark_written(mesh_video, meshes.key + decoded.key)
    if not reuse_video:
        digests["video"] = _mark_written(out / video_rel, decoded.key)
    if anyone:
        outputs["mesh_overlay"] = str(mesh_video)
    files = {k: digests.get(k) or file_digest(outputs[k]) for k in OUTPUT_FILE_KEYS if k in outputs}
    attrs = {"outputs": outputs, "name": name, "files": files}
    if is_url(output_root):
        stem = Path(video_rel).stem
        written = [Path(outputs[k]) for k in OUTPUT_FILE_KEYS if k in outputs]
        gone = [out / rel for rel in (f"labels/{stem}.npy", f"overlays/{stem}.mp4", f"tapvid/{stem}.pkl",
                                      f"meshes/{stem}.mp4") if not (out / rel).exists()]
        attrs["remote"] = publish(output_root, out, written, gone)
        attrs["outputs"] = {k: (_to_url(output_root, out, v) if k in OUTPUT_FILE_KEYS else v) for k, v in outputs.items()}
    return {}, attrs


def _to_url(output_root, local_root: Path, path) -> str:
    from storage.outputs import join

    return join(output_root, Path(path).relative_to(local_root).as_posix())
