"""Mesh-recovery benchmark: the default backend (BlazePose + tracking + Anny fitting) measured on
rendered synthetic scenes against exact ground truth and on the real Sports2D clip.

Synthetic ("person" render style, so that the detector fires): detector keypoint error, vertex
reprojection error at the 256-px scale, frames with a mesh, and the label-quality figures of
the whole pipeline next to those of the oracle mesh source on the same scene.
Real clip: people found per frame, share of frames with each person fitted, fit residual,
overlay video. Speed: detection frames/s and fitting person-frames/s at 640x360, medians.

    .venv/bin/python bench/mesh_recovery.py [--frames 60] [--json out.json] [--out outputs/bench_mesh]
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from anthrotap.annotate import AnnotateConfig, annotate_video
from anthrotap.body import load_body_model
from anthrotap.mesh.keypoints import KeypointModel
from anthrotap.camera import project
from anthrotap.mesh.detect import detect_people
from anthrotap.mesh.fit import fit_people
from anthrotap.flow import compute_flows
from anthrotap.mesh.landmarks import BLAZEPOSE_TO_FIT
from anthrotap.mesh import meshes_from_fit
from anthrotap.pipeline import TrackConfig, annotate_meshes, sample_track_vertices
from anthrotap.mesh.recall import recover_missed
from anthrotap.synth import OracleConfig, SceneConfig, generate_scene, oracle_meshes, render_scene
from anthrotap.synth.evaluate import align_people, ground_truth_tracks, label_quality
from anthrotap.mesh.track import track_people
from anthrotap.video import DecodeConfig

ROOT = Path(__file__).resolve().parent.parent
SCENES = {"1p": dict(n_people=1, seed=2), "2p": dict(n_people=2, seed=7, depth_range_m=(4.0, 6.0)),
          "2p occluder": dict(n_people=2, seed=8, n_occluders=1)}


def synthetic(body, name, scene_kw, frames, ids):
    scene = generate_scene(SceneConfig(n_frames=frames, **scene_kw), body)
    video = render_scene(scene, body.rest_vertices, style="person")
    t0 = time.perf_counter()
    det = detect_people(video, scene.config.fps)
    t_det = time.perf_counter() - t0
    tracks = track_people(det)
    tracks, _ = recover_missed(video, tracks)
    sel = BLAZEPOSE_TO_FIT
    t0 = time.perf_counter()
    fit = fit_people(tracks.keypoints[:, :, sel], tracks.confidence[:, :, sel], tracks.world[:, :, sel],
                     tracks.observed, tracks.span, scene.intrinsics, body)
    t_fit = time.perf_counter() - t0
    meshes = meshes_from_fit(tracks, fit, scene.intrinsics, body)
    verts, tracked, matches = align_people(meshes.vertices, meshes.tracked, scene)
    km = KeypointModel(body)
    scale = 256.0 / max(scene.config.width, scene.config.height)
    kp_err, v_err = [], []
    for r, c in matches:
        gt_kp, _ = project(km.from_vertices(scene.vertices[c]), scene.intrinsics)
        obs = tracks.observed[r]
        conf = tracks.confidence[r][:, sel] > 0.5
        e = np.linalg.norm(tracks.keypoints[r][:, sel] - gt_kp, axis=-1)[obs & conf.any(1)]
        kp_err.append(e[conf[obs & conf.any(1)]])
        ok = tracked[c]
        pv, _ = project(verts[c, ok], scene.intrinsics)
        pg, _ = project(scene.vertices[c, ok], scene.intrinsics)
        v_err.append(np.linalg.norm(pv - pg, axis=-1).ravel() * scale)
    flows = compute_flows(video)
    truth = ground_truth_tracks(scene, ids)
    fitted = label_quality(annotate_meshes(verts, tracked, scene.faces, scene.intrinsics, ids, flows=flows), truth,
                           (scene.config.height, scene.config.width))
    oracle = oracle_meshes(scene, body, OracleConfig(seed=1))
    reference = label_quality(annotate_meshes(oracle.vertices, oracle.tracked, scene.faces, scene.intrinsics, ids,
                                              flows=flows), truth, (scene.config.height, scene.config.width))
    cat = lambda xs: np.concatenate(xs) if xs else np.array([np.nan])
    return {
        "scene": name, "people": int(scene.vertices.shape[0]), "tracks_found": meshes.n_people,
        "frames_with_mesh_share": float(tracked.mean()),
        "keypoint_error_px_median": float(np.median(cat(kp_err))),
        "vertex_error_256_median": float(np.median(cat(v_err))), "vertex_error_256_mean": float(np.mean(cat(v_err))),
        "detection_fps": frames / t_det, "fit_person_frames_per_s": float(tracks.span.sum() / t_fit),
        "fit": {k: fitted[k] for k in ("erroneous_removed", "good_kept", "tracks_kept")} | {
            "delta_avg_after": fitted["after"]["delta_avg"], "erroneous_share_after": fitted["after"]["erroneous_share"]},
        "oracle": {k: reference[k] for k in ("erroneous_removed", "good_kept", "tracks_kept")} | {
            "delta_avg_after": reference["after"]["delta_avg"],
            "erroneous_share_after": reference["after"]["erroneous_share"]},
    }


def real_clip(out: Path):
    video = ROOT / "data" / "samples" / "sports2d_demo.mp4"
    s = annotate_video(video, out, AnnotateConfig(decode=DecodeConfig(max_side=640)))
    ppf = np.bincount(s["people_per_frame"], minlength=3).tolist()
    detected = np.bincount(s["mesh_recovery_stats"]["detected_per_frame"], minlength=3).tolist()
    n = s["frames"]
    return {"frames": n, "detected_people_per_frame_hist": detected, "meshed_people_per_frame_hist": ppf,
            "tracks": s["people"], "share_of_frames_fitted_per_track": [round(v / n, 3) for v in s["frames_with_mesh_per_person"]],
            "fit_residual_px_median": s["fit_residual_px_median"], "flagged_frames": s["flagged_frames"],
            "recall": s["mesh_recovery_stats"]["recall"], "seconds": s["seconds"],
            "mesh_recovery_person_frames_per_s": float(sum(s["observed_frames_per_person"]) / s["seconds"]["mesh_recovery"]),
            "overlay": s["outputs"]["mesh_overlay"], "tracks_overlay": s["outputs"]["overlay"]}


def speed(body, repeats: int):
    """Medians over repeats: detection frames/s on the real clip at 640x360 (with and without tile
    search) and fitting person-frames/s on exact keypoints of a 2-person, 120-frame scene."""
    from anthrotap.mesh.detect import DetectionConfig
    from anthrotap.mesh.fit import FitConfig
    from anthrotap.mesh.landmarks import FIT_NAMES
    from anthrotap.video import read_frames

    frames, fps = read_frames(ROOT / "data" / "samples" / "sports2d_demo.mp4", DecodeConfig(max_side=640, max_frames=120))
    out = {}
    for label, cfg in (("detection_fps_tiles_every_4", DetectionConfig()), ("detection_fps_no_tiles", DetectionConfig(tile_every=0))):
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            detect_people(frames, fps, cfg)
            runs.append(len(frames) / (time.perf_counter() - t0))
        out[label] = float(np.median(runs))
    scene = generate_scene(SceneConfig(n_people=2, n_frames=120, seed=2), body)
    km = KeypointModel(body)
    k3 = np.stack([km.from_vertices(scene.vertices[p]) for p in range(2)])
    k2, _ = project(k3, scene.intrinsics)
    hips = [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]
    world = k3 - k3[:, :, hips].mean(2, keepdims=True)
    ones = np.ones((2, 120), bool)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit_people(k2, np.ones(k2.shape[:3], np.float32), world, ones, ones, scene.intrinsics, body, FitConfig())
        runs.append(240 / (time.perf_counter() - t0))
    out["fit_person_frames_per_s"] = float(np.median(runs))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_mesh")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    body = load_body_model()
    ids = sample_track_vertices(body.rest_vertices, TrackConfig(vertices_per_person=300))
    rows = [synthetic(body, name, kw, args.frames, ids) for name, kw in SCENES.items()]
    print(f"{'scene':12s} {'found':>5s} {'mesh%':>6s} {'kp px':>6s} {'v@256':>6s} {'det fps':>7s} {'fit pf/s':>8s} | "
          f"{'removed':>7s} {'kept':>5s} {'d_avg':>5s} {'err%':>5s} | oracle {'removed':>7s} {'kept':>5s} {'d_avg':>5s} {'err%':>5s}")
    for r in rows:
        f, o = r["fit"], r["oracle"]
        print(f"{r['scene']:12s} {r['tracks_found']:>2d}/{r['people']:<2d} {r['frames_with_mesh_share']:6.2f} "
              f"{r['keypoint_error_px_median']:6.1f} {r['vertex_error_256_median']:6.2f} {r['detection_fps']:7.1f} "
              f"{r['fit_person_frames_per_s']:8.1f} | {f['erroneous_removed']:7.3f} {f['good_kept']:5.3f} "
              f"{f['delta_avg_after']:5.3f} {100 * f['erroneous_share_after']:5.1f} | oracle {o['erroneous_removed']:7.3f} "
              f"{o['good_kept']:5.3f} {o['delta_avg_after']:5.3f} {100 * o['erroneous_share_after']:5.1f}")
    real = real_clip(args.out)
    print("Sports2D demo clip (640x360):", json.dumps(real, indent=1))
    rates = speed(body, args.repeats)
    print(f"speed (medians of {args.repeats}; targets: detection >= 15 frames/s, fitting >= 10 person-frames/s):",
          json.dumps(rates, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"synthetic": rows, "real": real, "speed": rates}, indent=1))


if __name__ == "__main__":
    main()
