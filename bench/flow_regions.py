"""Flow only where the tracks are: DIS on the union of the person boxes of each frame pair
(with a margin) instead of the whole frame, measured against whole-frame flow.

Tracks live on people, so the filter reads the flow only at projected mesh vertices. This runs
the default mesh recovery once, then the flow twice: whole frame (the stage as shipped) and
cropped to the union of the tracked people's projected boxes in both frames of the pair, grown by
``--margin`` (share of the box side, at least 16 px; DIS needs context for its coarse levels);
outside the crop the flow is left at zero, which no track reads. Reported: DIS seconds for both
and their ratio, the share of frame area computed, the end-point difference of the two flows at
the track positions, and how many transition decisions of the filter change (erroneous flags,
valid transitions, kept tracks). Inputs: the real Sports2D clip and a rendered 3-person scene
(person style), at 640x360.

The lever is not in the pipeline: the flow stage would have to wait for mesh recovery (it runs
beside it today, on a core mesh recovery leaves idle part of the time), which this bench weighs.

    .venv/bin/python bench/flow_regions.py [--frames 120] [--margin 0.25]
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def union_boxes(tracks: np.ndarray, tracked: np.ndarray, size_hw, margin: float) -> list:
    """Per pair t: (x0, y0, x1, y1) int of the tracked points of frames t and t+1, grown by
    ``margin`` x the box side (at least 16 px), clipped to the image; None when nobody is tracked.

    tracks : (N, T, 2) px; tracked : (N, T) bool
    """
    H, W = size_hw
    out = []
    for t in range(tracks.shape[1] - 1):
        pts = np.concatenate([tracks[tracked[:, t], t], tracks[tracked[:, t + 1], t + 1]])
        pts = pts[np.isfinite(pts).all(-1)]
        if not len(pts):
            out.append(None)
            continue
        (x0, y0), (x1, y1) = pts.min(0), pts.max(0)
        mx, my = max(16.0, margin * (x1 - x0)), max(16.0, margin * (y1 - y0))
        box = (int(max(0, np.floor(x0 - mx))), int(max(0, np.floor(y0 - my))),
               int(min(W, np.ceil(x1 + mx))), int(min(H, np.ceil(y1 + my))))
        out.append(box if box[2] - box[0] >= 32 and box[3] - box[1] >= 32 else None)
    return out


def _dis(preset: str = "medium"):
    from anthrotap.flow import _PRESETS

    return cv2.DISOpticalFlow_create(_PRESETS[preset])


def region_flows(gray: list, boxes: list, preset: str = "medium"):
    """DIS forward/backward (:func:`anthrotap.flow.flow_pair`) on each pair's box only of the
    (H, W) uint8 frames ``gray``; zero elsewhere. Returns (fwd, bwd, seconds)."""
    from anthrotap.flow import flow_pair

    H, W = gray[0].shape
    fwd = np.zeros((len(gray) - 1, H, W, 2), np.float32)
    bwd = np.zeros_like(fwd)
    dis = _dis(preset)
    t0 = time.perf_counter()
    for t, box in enumerate(boxes):
        if box is None:
            continue
        x0, y0, x1, y1 = box
        a, b = np.ascontiguousarray(gray[t][y0:y1, x0:x1]), np.ascontiguousarray(gray[t + 1][y0:y1, x0:x1])
        fwd[t, y0:y1, x0:x1], bwd[t, y0:y1, x0:x1] = flow_pair(dis, a, b)
    return fwd, bwd, time.perf_counter() - t0


def compare(name: str, frames, meshes, ids, margin: float) -> dict:
    from anthrotap.filtering import filter_tracks
    from anthrotap.flow import _gray, flow_pair
    from anthrotap.pipeline import project_tracks, visibility_sequence
    from anthrotap.sampling import bilinear_sample

    T, H, W = frames.shape[:3]
    projected = project_tracks(meshes.vertices, meshes.tracked, ids, meshes.intrinsics)
    vis = visibility_sequence(meshes.vertices, meshes.tracked, meshes.faces, ids) & projected.in_view
    # whole frame, timed the same way (one DIS object, both directions per pair, as the stage)
    dis = _dis()
    gray = [_gray(f) for f in frames]
    fwd = np.empty((T - 1, H, W, 2), np.float32)
    bwd = np.empty_like(fwd)
    t0 = time.perf_counter()
    for t in range(T - 1):
        fwd[t], bwd[t] = flow_pair(dis, gray[t], gray[t + 1])
    whole_s = time.perf_counter() - t0
    boxes = union_boxes(projected.tracks, projected.tracked, (H, W), margin)
    rf, rb, region_s = region_flows(gray, boxes)
    area = np.mean([0.0 if b is None else (b[2] - b[0]) * (b[3] - b[1]) / (H * W) for b in boxes])
    # end-point difference at the points the filter reads (tracked points in frame t)
    diffs = []
    for t in range(T - 1):
        ok = projected.tracked[:, t] & np.isfinite(projected.tracks[:, t]).all(-1)
        if ok.any():
            a, _ = bilinear_sample(fwd[t], projected.tracks[ok, t])
            b, _ = bilinear_sample(rf[t], projected.tracks[ok, t])
            diffs.append(np.linalg.norm(a - b, axis=-1))
    d = np.concatenate(diffs) if diffs else np.zeros(0)
    full = filter_tracks(projected.tracks, projected.tracked, vis, fwd, bwd)
    crop = filter_tracks(projected.tracks, projected.tracked, vis, rf, rb)
    exists = projected.tracked[:, :-1] & projected.tracked[:, 1:]
    return {"input": name, "frames": T, "size": f"{W}x{H}", "tracks": int(projected.tracks.shape[0]),
            "whole_frame_dis_s": round(whole_s, 2), "region_dis_s": round(region_s, 2),
            "region_over_whole": round(region_s / whole_s, 3), "area_share": round(float(area), 3),
            "epe_diff_px_median": round(float(np.median(d)), 4) if len(d) else None,
            "epe_diff_px_p99": round(float(np.percentile(d, 99)), 3) if len(d) else None,
            "erroneous_flags_changed": round(float((full.erroneous != crop.erroneous)[exists].mean()), 5),
            "valid_transitions_changed": round(float((full.valid_transition != crop.valid_transition)[exists].mean()), 5),
            "kept_tracks_changed": int((full.keep != crop.keep).sum())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--margin", type=float, default=0.25)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    from anthrotap.body import load_body_model
    from anthrotap.camera import Intrinsics
    from anthrotap.mesh import recover_meshes
    from anthrotap.pipeline import TrackConfig, sample_track_vertices
    from anthrotap.synth import SceneConfig, generate_scene, render_scene
    from anthrotap.video import DecodeConfig, read_frames

    body = load_body_model()
    ids = sample_track_vertices(body.rest_vertices, TrackConfig())
    rows = []
    frames, fps = read_frames(ROOT / "data" / "samples" / "sports2d_demo.mp4", DecodeConfig(max_side=640, max_frames=args.frames))
    meshes = recover_meshes(frames, fps, intrinsics=Intrinsics.default(frames.shape[2], frames.shape[1]), body=body)
    rows.append(compare("Sports2D clip (2 people)", frames, meshes, ids, args.margin))
    print(json.dumps(rows[-1]), flush=True)
    scene = generate_scene(SceneConfig(n_people=3, n_frames=args.frames, seed=3), body)
    video = render_scene(scene, body.rest_vertices, style="person")
    meshes = recover_meshes(video, scene.config.fps, intrinsics=scene.intrinsics, body=body)
    rows.append(compare("rendered 3 people", video, meshes, ids, args.margin))
    print(json.dumps(rows[-1]), flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
