"""Mesh-recovery benchmark: the default backend (BlazePose + tracking + Anny fitting) measured on
rendered synthetic scenes against exact ground truth and on the real Sports2D clip.

Synthetic ("person" render style, so that the detector fires, or with ``--style face`` the same
with hair and a face painted on; at 30 and 10 fps; people who cross,
are hidden, leave and return, or are small in a crowd; truth from the renderer's depth and
face-id buffers): people meshed / in view, identity switches, tracks per person, mirrored fits,
vertex reprojection error at the 256-px scale, and the label-quality figures after filtering
(delta_avg, erroneous share, labelled points per person-frame) next to the oracle mesh source's.
Real clip: people found per frame, share of frames with each person fitted, fit residual,
overlay video. Speed: detection frames/s and fitting person-frames/s at 640x360, medians.

    .venv/bin/python bench/mesh_recovery.py [--part synthetic real speed referee calls] [--fps 30 10] [--scenes ...]
        [--frames 60] [--json out.json] [--out outputs/bench_mesh] [--detection JSON]
        [--seed-offsets 0 1 2] [--style face]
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
from anthrotap.flow import compute_flows
from anthrotap.mesh import MeshRecoveryConfig, recover_meshes
from anthrotap.mesh.detect import detect_people
from anthrotap.mesh.fit import fit_people
from anthrotap.pipeline import TrackConfig, annotate_meshes, sample_track_vertices
from anthrotap.synth import OracleConfig, SceneConfig, generate_scene, oracle_meshes, render_scene
from anthrotap.synth.evaluate import align_people, ground_truth_tracks, identity_figures, label_quality
from anthrotap.video import DecodeConfig

ROOT = Path(__file__).resolve().parent.parent
#: name -> scene settings (30 fps; each is also run at 10 fps, Let's Dance's rate in AnthroTAP's training code)
SCENES = {"1p": dict(n_people=1, seed=2), "2p crossing": dict(n_people=2, seed=7, depth_range_m=(4.0, 6.0)),
          "2p + occluder": dict(n_people=2, seed=8, n_occluders=1),
          "2p leave+return": dict(n_people=2, seed=9, leave_and_return=True, depth_range_m=(4.0, 6.0)),
          "crowd 6 small": dict(n_people=6, seed=5, depth_range_m=(9.0, 16.0)),
          "crowd 6 line-up": dict(n_people=6, seed=5, depth_range_m=(9.0, 16.0), start_spread=0.9)}


def synthetic(body, name, scene_kw, frames, fps, ids, config: MeshRecoveryConfig, style: str = "person"):
    """One scene through the stage (``recover_meshes``) and the rest of the pipeline, judged by
    the renderer (:mod:`anthrotap.synth.referee`)."""
    scene = generate_scene(SceneConfig(n_frames=frames, fps=fps, **scene_kw), body)
    video = render_scene(scene, body.rest_vertices, style=style)
    t0 = time.perf_counter()
    meshes = recover_meshes(video, fps, config, scene.intrinsics, body)
    t_mesh = time.perf_counter() - t0
    km = KeypointModel(body)
    truth = ground_truth_tracks(scene, ids)
    shown = truth.visible.reshape(scene.vertices.shape[0], len(ids), -1).mean(1)  # (P, T) share of vertices shown
    ident = identity_figures(meshes.vertices, meshes.tracked, scene, km.from_vertices, visible_share=shown)
    verts, tracked, matches = align_people(meshes.vertices, meshes.tracked, scene)
    scale = 256.0 / max(scene.config.width, scene.config.height)
    v_err = []
    for r, c in matches:
        ok = tracked[c]
        pv, _ = project(verts[c, ok], scene.intrinsics)
        pg, _ = project(scene.vertices[c, ok], scene.intrinsics)
        v_err.append(np.linalg.norm(pv - pg, axis=-1).ravel() * scale)
    flows = compute_flows(video)
    size = (scene.config.height, scene.config.width)
    fitted = label_quality(annotate_meshes(verts, tracked, scene.faces, scene.intrinsics, ids, flows=flows), truth, size)
    oracle = oracle_meshes(scene, body, OracleConfig(seed=1))
    reference = label_quality(annotate_meshes(oracle.vertices, oracle.tracked, scene.faces, scene.intrinsics, ids,
                                              flows=flows), truth, size)
    cat = lambda xs: np.concatenate(xs) if xs else np.array([np.nan])
    n_view = max(ident["person_frames_in_view"], 1)
    pick = lambda q: {k: q[k] for k in ("erroneous_removed", "good_kept", "tracks_kept")} | {
        "delta_avg_after": q["after"]["delta_avg"], "erroneous_share_after": q["after"]["erroneous_share"],
        "labelled_points_per_person_frame": q["after"]["labelled_points"] / n_view}
    return {
        "scene": name, "fps": fps, "frames": frames, "people": int(scene.vertices.shape[0]),
        "tracks_found": meshes.n_people, **ident,
        "vertex_error_256_median": float(np.median(cat(v_err))), "vertex_error_256_mean": float(np.mean(cat(v_err))),
        "mesh_recovery_s": t_mesh, "person_frames_per_s": float(meshes.observed.sum() / t_mesh),
        "fit": pick(fitted), "oracle": pick(reference),
    }


def referee_agreement(body, ids, frames: int = 20) -> dict:
    """Share of in-view sampled vertices on which the renderer's truth and exact ray casting agree."""
    from anthrotap.synth import ground_truth_visibility
    from anthrotap.synth.referee import rendered_truth

    out = {}
    for name in ("2p crossing", "2p + occluder", "crowd 6 small"):
        scene = generate_scene(SceneConfig(n_frames=frames, **SCENES[name]), body)
        truth = rendered_truth(scene, ids)
        P, T = scene.vertices.shape[:2]
        ray = ground_truth_visibility(scene, ids).transpose(0, 2, 1).reshape(P * len(ids), T) & truth.in_view
        out[name] = {"agreement": float((truth.visible == ray)[truth.in_view].mean()),
                     "vertices_in_view": int(truth.in_view.sum())}
    return out


def print_synthetic(rows) -> None:
    print(f"| scene | fps | tracks/people | meshed (not mostly hidden) | ID sw | tracks per person | mirrored | v@256 med | pf/s | "
          f"d_avg | err% | pts/pf | oracle d_avg | oracle err% | oracle pts/pf |")
    print("|" + "---|" * 15)
    for r in rows:
        f, o = r["fit"], r["oracle"]
        print(f"| {r['scene']} | {r['fps']:g} | {r['tracks_found']}/{r['people']} | {r['meshed_share']:.2f} "
              f"({r['meshed_share_shown']:.2f}) | "
              f"{r['identity_switches']} | {r['tracks_per_person']} | {100 * r['mirrored_share']:.1f}% | "
              f"{r['vertex_error_256_median']:.2f} | {r['person_frames_per_s']:.1f} | {f['delta_avg_after']:.3f} | "
              f"{100 * f['erroneous_share_after']:.1f} | {f['labelled_points_per_person_frame']:.1f} | "
              f"{o['delta_avg_after']:.3f} | {100 * o['erroneous_share_after']:.1f} | "
              f"{o['labelled_points_per_person_frame']:.1f} |", flush=True)


def print_seed_means(rows, args) -> None:
    """Per scene and rate, the mean and spread over the seeds run (``--seed-offsets``)."""
    print("\n| scene | fps | seeds | d_avg mean (min-max) | err% mean | pts/pf mean | meshed mean (min-max) | ID sw total |")
    print("|" + "---|" * 8)
    per = len(args.seed_offsets)
    for i in range(0, len(rows), per):
        group = rows[i:i + per]
        d = [r["fit"]["delta_avg_after"] for r in group]
        m = [r["meshed_share"] for r in group]
        print(f"| {args.scenes[(i // per) % len(args.scenes)]} | {group[0]['fps']:g} | {per} | {np.nanmean(d):.3f} "
              f"({np.nanmin(d):.3f}-{np.nanmax(d):.3f}) | "
              f"{100 * np.nanmean([r['fit']['erroneous_share_after'] for r in group]):.1f} | "
              f"{np.mean([r['fit']['labelled_points_per_person_frame'] for r in group]):.1f} | "
              f"{np.mean(m):.2f} ({min(m):.2f}-{max(m):.2f}) | {sum(r['identity_switches'] for r in group)} |", flush=True)


def real_clip(out: Path, config: MeshRecoveryConfig | None = None):
    video = ROOT / "data" / "samples" / "sports2d_demo.mp4"
    s = annotate_video(video, out, AnnotateConfig(decode=DecodeConfig(max_side=640),
                                                  mesh_recovery=config or MeshRecoveryConfig()))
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
    """Medians over repeats on the real clip (120 frames, 640x360): seconds of each sub-step of
    the default mesh recovery (detection with one and two tile levels, tracking, crop re-runs,
    re-linking, left/right repair, silhouette masks, fitting with and without them) and
    person-frames/s end to end (default path); plus fitting
    person-frames/s on exact keypoints of a 2-person, 120-frame scene."""
    from anthrotap.mesh.detect import DetectionConfig
    from anthrotap.mesh.fit import FitConfig
    from anthrotap.mesh.landmarks import BLAZEPOSE_TO_FIT, FIT_NAMES
    from anthrotap.mesh.orientation import repair_left_right
    from anthrotap.mesh.recall import recover_missed
    from anthrotap.mesh.reid import relink_tracks
    from anthrotap.mesh.silhouette import person_silhouettes
    from anthrotap.mesh.track import TrackingConfig, drop_short_tracks, track_people
    from anthrotap.camera import Intrinsics
    from anthrotap.video import read_frames

    frames, fps = read_frames(ROOT / "data" / "samples" / "sports2d_demo.mp4", DecodeConfig(max_side=640, max_frames=120))
    K = Intrinsics.default(frames.shape[2], frames.shape[1])
    steps: dict[str, list] = {}

    def timed(name, fn, *a, **kw):
        t0 = time.perf_counter()
        out = fn(*a, **kw)
        steps.setdefault(name, []).append(time.perf_counter() - t0)
        return out

    from anthrotap.mesh.silhouette import mask_pool

    def default_path(runtime: str, label: str) -> int:
        """The stage's default steps with BlazePose on ``runtime``; returns person-frames fitted."""
        config = DetectionConfig(runtime=runtime)
        pool = mask_pool()
        det = timed(f"{label}: detection, 2 tile levels, masks", detect_people, frames, fps, config, pool)
        tracks = timed(f"{label}: tracking", track_people, det, TrackingConfig(min_track_frames=2))
        tracks, _ = timed(f"{label}: crop re-runs", recover_missed, frames, tracks, config, None, pool)
        tracks, _ = timed(f"{label}: re-linking", relink_tracks, frames, tracks)
        tracks = drop_short_tracks(tracks, 10, TrackingConfig().min_height_px)
        tracks, _ = timed(f"{label}: left/right repair", repair_left_right, tracks)
        sil = timed(f"{label}: silhouette masks from the detection runs", person_silhouettes, frames, tracks, None, None,
                    pool)
        sel = BLAZEPOSE_TO_FIT
        timed(f"{label}: fitting (with silhouettes)", fit_people, tracks.keypoints[:, :, sel],
              tracks.confidence[:, :, sel], tracks.world[:, :, sel], tracks.observed, tracks.span, K, body, None, sil)
        return int(tracks.observed.sum())

    person_frames: dict[str, list] = {}
    for _ in range(repeats):
        for runtime, label in (("mediapipe", "mediapipe graph (before)"), ("litert", "LiteRT one pass (default)")):
            person_frames.setdefault(label, []).append(default_path(runtime, label))
        timed("mediapipe graph: detection, detector tiles (option)", detect_people, frames, fps,
              DetectionConfig(runtime="mediapipe", tile_search="detector"), mask_pool())
    out = {"seconds": {k: float(np.median(v)) for k, v in steps.items()}, "frames": len(frames)}
    for label, counts in person_frames.items():
        total = sum(v for k, v in out["seconds"].items() if k.startswith(label + ":"))
        out[label] = {"person_frames": int(np.median(counts)), "seconds_total": total,
                      "person_frames_per_s_end_to_end": float(np.median(counts)) / total}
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
    out["fit_person_frames_per_s_exact_keypoints"] = float(np.median(runs))
    return out


def calls(repeats_frames: int = 30) -> dict:
    """Milliseconds per model call (medians over the first frames of the Sports2D clip at 640x360,
    warm): mediapipe's PoseLandmarker graph (VIDEO and IMAGE mode on the frame, IMAGE on a 384 px
    crop) and the LiteRT runtime's detector and landmark model (anthrotap.mesh.blazepose)."""
    import cv2

    from anthrotap.mesh import detect as D
    from anthrotap.mesh.blazepose import BlazePose
    from anthrotap.video import read_frames

    frames, fps = read_frames(ROOT / "data" / "samples" / "sports2d_demo.mp4",
                              DecodeConfig(max_side=640, max_frames=repeats_frames))
    config = D.DetectionConfig(runtime="mediapipe")
    D._import_mediapipe()
    out = {}

    def ms(name, fn, items):
        times = []
        for i, item in enumerate(items):
            t0 = time.perf_counter()
            fn(i, item)
            times.append(time.perf_counter() - t0)
        out[name] = round(1000 * float(np.median(times)), 1)

    with D._landmarker(config, video_mode=True, num_poses=config.num_poses, masks=True) as lm:
        ms("mediapipe VIDEO, frame", lambda i, f: lm.detect_for_video(D._mp_image(f), int(i * 1000 / fps)), frames)
    with D._landmarker(config, video_mode=False, num_poses=config.num_poses, masks=True) as lm:
        ms("mediapipe IMAGE, frame", lambda i, f: lm.detect(D._mp_image(f)), frames)
    crops = [cv2.resize(np.ascontiguousarray(f[:, 140:500]), (384, 384)) for f in frames]
    with D._landmarker(config, video_mode=False, num_poses=1, masks=True) as lm:
        ms("mediapipe IMAGE, 384 px crop", lambda i, c: lm.detect(D._mp_image(c)), crops)
    bp = BlazePose(threads=2)
    ms("LiteRT detector, frame", lambda i, f: bp.detect(f), frames)
    rois = [(f, found[0][0]) for f in frames if (found := bp.detect(f))]
    ms("LiteRT landmark model with mask, one ROI", lambda i, fr: bp.landmarks(fr[0], fr[1], True), rois)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--fps", type=float, nargs="+", default=[30.0, 10.0])
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--part", nargs="+", default=["synthetic", "real", "speed"],
                        choices=["synthetic", "real", "speed", "referee", "calls"])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench_mesh")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--runtime", choices=["litert", "mediapipe"], default="litert",
                        help="BlazePose runtime for the synthetic and real parts (DetectionConfig.runtime)")
    parser.add_argument("--style", default="person", choices=["person", "face"],
                        help="render style of the synthetic scenes (anthrotap.synth.render.STYLES): 'face' adds hair, "
                             "eyes, brows and a mouth to the 'person' style")
    parser.add_argument("--seed-offsets", type=int, nargs="+", default=[0],
                        help="run each synthetic scene with its seed plus each of these (e.g. 0 1 2: three "
                             "seeds) and print the means; single 60-frame scenes move a lot with small changes")
    parser.add_argument("--detection", type=json.loads, default={},
                        help='other DetectionConfig fields for the synthetic and real parts, as JSON: \'{"small_tile_every": 16}\'')
    parser.add_argument("--mesh-settings", type=json.loads, default={},
                        help='other MeshRecoveryConfig fields for the synthetic and real parts, as JSON: '
                             '\'{"silhouette": {"weight": 20}}\'')
    args = parser.parse_args()
    body = load_body_model()
    ids = sample_track_vertices(body.rest_vertices, TrackConfig(vertices_per_person=300))
    report = {}
    from anthrotap.mesh.detect import DetectionConfig

    mesh_config = MeshRecoveryConfig(**{**args.mesh_settings,
                                        "detection": DetectionConfig(runtime=args.runtime, **args.detection)})
    if "synthetic" in args.part:
        rows = []
        for fps in args.fps:
            for name in args.scenes:
                for offset in args.seed_offsets:
                    kw = dict(SCENES[name], seed=SCENES[name]["seed"] + offset)
                    label = name if offset == 0 else f"{name} (seed {kw['seed']})"
                    rows.append(synthetic(body, label, kw, args.frames, fps, ids, mesh_config, args.style))
                    print(f"{label} at {fps:g} fps: "
                          f"{json.dumps({k: v for k, v in rows[-1].items() if k not in ('fit', 'oracle')})}", flush=True)
        print(f"\nSynthetic scenes ({args.frames} frames, 640x360, '{args.style}' style; label figures after filtering; "
              "truth from the renderer):\n")
        print_synthetic(rows)
        if len(args.seed_offsets) > 1:
            print_seed_means(rows, args)
        report["synthetic"] = rows
    if "referee" in args.part:
        report["referee"] = referee_agreement(body, ids)
        print("renderer truth vs exact ray casting (20 frames, 300 vertices per person):", json.dumps(report["referee"]))
    if "real" in args.part:
        report["real"] = real_clip(args.out, mesh_config)
        print("Sports2D demo clip (640x360):", json.dumps(report["real"], indent=1))
    if "calls" in args.part:
        report["calls"] = calls()
        print("ms per call (medians, 30 Sports2D frames at 640x360, warm; LiteRT with 2 threads):",
              json.dumps(report["calls"], indent=1))
    if "speed" in args.part:
        report["speed"] = speed(body, args.repeats)
        print(f"speed (medians of {args.repeats}, warm process, Sports2D clip 120 frames at 640x360):",
              json.dumps(report["speed"], indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
