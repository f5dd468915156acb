"""Per-stage throughput, peak memory and cache bytes, for videos of several lengths.

For each length (default 100 and 300 frames; add 1000 with --lengths) and each input (a
synthetic 3-person scene at 640x360 with the oracle mesh source, and the real Sports2D clip
looped to length with the default mesh-recovery backend), a fresh subprocess runs every stage
once, in pipeline order, and reports: seconds and throughput per stage (decode frames/s, mesh
recovery person-frames/s, visibility frames/s, flow pairs/s, filtering and metrics points/s),
end-to-end wall time, the process's peak resident memory after each stage (VmHWM), and the
stage's cache bytes per frame. Then the scaling exponent of time and memory with length
(log-log slope between the shortest and longest run), and with people per frame (synthetic
scenes of 1-4 people at the shortest length). Medians over --repeats subprocess runs.

    .venv/bin/python bench/stages.py [--lengths 100 300 1000] [--repeats 1] [--json out.json]
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run_one(kind: str, length: int, people: int = 3) -> dict:
    """All stages once in this process (called in a subprocess)."""
    from anthrotap.annotate import AnnotateConfig
    from anthrotap.body import load_body_model
    from anthrotap.filtering import filter_tracks, training_visibility
    from anthrotap.flow import compute_flows
    from anthrotap.mesh import mesh_arrays, recover_meshes
    from anthrotap.metrics import trajectory_complexity, trajectory_diversity
    from anthrotap.pipeline import project_tracks, sample_track_vertices, visibility_sequence
    from anthrotap.synth import SceneConfig, generate_scene, render_scene
    from anthrotap.video import DecodeConfig, read_frames
    from storage import StageCache

    cfg = AnnotateConfig()
    body = load_body_model()
    cache = StageCache(tempfile.mkdtemp(prefix="bench-stages-"))
    out = {"kind": kind, "frames": length, "stages": {}}

    def stage(name, fn, units, unit_name, arrays=None):
        t0 = time.perf_counter()
        value = fn()
        sec = time.perf_counter() - t0
        entry = {"seconds": round(sec, 3), unit_name: round(units / sec, 2) if sec > 0 else None,
                 "peak_rss_mb": round(peak_rss_mb(), 1)}
        if arrays is not None:
            stored = cache.put(name, name, arrays(value))
            entry["cache_bytes_per_frame"] = round(sum(f.stat().st_size for f in stored.path.rglob("*")
                                                       if f.is_file()) / length)
        out["stages"][name] = entry
        return value

    start = time.perf_counter()
    if kind == "synthetic":
        scene = generate_scene(SceneConfig(n_people=people, n_frames=length, seed=31), body)
        frames = stage("decode", lambda: render_scene(scene, body.rest_vertices), length, "frames_per_s",
                       lambda f: {"frames": f})
        fps = scene.config.fps
        meshes = stage("mesh_recovery", lambda: recover_meshes(frames, fps, cfg.mesh_recovery.model_copy(
            update={"backend": "oracle"}), body=body, scene=scene), people * length, "person_frames_per_s",
            lambda m: mesh_arrays(m)[0])
    else:
        src, fps = read_frames(ROOT / "data" / "samples" / "sports2d_demo.mp4", DecodeConfig(max_side=640))
        loop = np.concatenate([src, src[::-1]])  # ping-pong so motion stays continuous
        frames = stage("decode", lambda: np.ascontiguousarray(np.resize(loop, (length,) + loop.shape[1:])), length,
                       "frames_per_s", lambda f: {"frames": f})
        meshes = stage("mesh_recovery", lambda: recover_meshes(frames, fps, cfg.mesh_recovery, body=body),
                       length, "frames_per_s", lambda m: mesh_arrays(m)[0])
        out["stages"]["mesh_recovery"]["person_frames_per_s"] = round(
            float(meshes.observed.sum()) / out["stages"]["mesh_recovery"]["seconds"], 2)
    ids = sample_track_vertices(body.rest_vertices, cfg.tracks)
    proj = stage("projection", lambda: project_tracks(meshes.vertices, meshes.tracked, ids, meshes.intrinsics),
                 length, "frames_per_s", lambda p: {"tracks": p.tracks})
    vis = stage("visibility", lambda: visibility_sequence(meshes.vertices, meshes.tracked, meshes.faces, ids,
                                                          cfg.visibility) & proj.in_view,
                length, "frames_per_s", lambda v: {"visible": v})
    flows = stage("flow", lambda: compute_flows(frames, cfg.flow, quantised=True), length - 1, "pairs_per_s",
                  lambda f: {"forward": f[0], "backward": f[1]})
    N = proj.tracks.shape[0]
    res = stage("filtering", lambda: filter_tracks(proj.tracks, proj.tracked, vis, flows[0], flows[1], cfg.filtering),
                N * length, "points_per_s", lambda r: {"keep": r.keep, "valid": r.valid_transition})
    label = training_visibility(res, proj.tracked, vis)
    H, W = frames.shape[1:3]
    stage("metrics", lambda: (trajectory_complexity(proj.tracks, label, (H, W)),
                              trajectory_diversity(proj.tracks, label, (H, W))), N * length, "points_per_s")
    out["end_to_end_s"] = round(time.perf_counter() - start, 2)
    out["peak_rss_mb"] = round(peak_rss_mb(), 1)
    out["people"] = int(meshes.n_people)
    return out


def _child(kind: str, length: int, people: int) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--child", kind, str(length), str(people)], capture_output=True,
                          text=True, cwd=ROOT)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if not line:
        raise SystemExit(f"{kind} {length} {people}: child failed\n{proc.stderr[-3000:]}")
    return json.loads(line[0][7:])


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[100, 300])
    parser.add_argument("--kinds", nargs="+", default=["synthetic", "sports2d"])
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--people", type=int, nargs="+", default=[1, 2, 3, 4],
                        help="synthetic scenes at the shortest length with these people counts (scaling with people)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print("RESULT " + json.dumps(run_one(args.child[0], int(args.child[1]), int(args.child[2]))))
        return
    results = []
    for kind in args.kinds:
        for length in args.lengths:
            runs = []
            for _ in range(args.repeats):
                runs.append(_child(kind, length, 3))
            best = sorted(runs, key=lambda r: r["end_to_end_s"])[len(runs) // 2]  # the median run
            results.append(best)
            shares = {s: round(v["seconds"] / best["end_to_end_s"], 3) for s, v in best["stages"].items()}
            print(f"{kind:9s} T={length:5d} people={best['people']} end-to-end {best['end_to_end_s']:7.1f} s  "
                  f"peak RSS {best['peak_rss_mb']:7.0f} MB  shares {shares}")
            for s, v in best["stages"].items():
                rate = {k: v[k] for k in v if k.endswith("_per_s")}
                print(f"    {s:14s} {v['seconds']:8.2f} s  {rate}  RSS after {v['peak_rss_mb']:.0f} MB  "
                      f"cache {v.get('cache_bytes_per_frame', '-')} B/frame")
    scaling = {}
    for kind in args.kinds:
        rows = sorted((r for r in results if r["kind"] == kind), key=lambda r: r["frames"])
        if len(rows) >= 2:
            a, b = rows[0], rows[-1]
            lt = np.log(b["frames"] / a["frames"])
            scaling[kind] = {"time_exponent": round(float(np.log(b["end_to_end_s"] / a["end_to_end_s"]) / lt), 3),
                             "memory_exponent": round(float(np.log(b["peak_rss_mb"] / a["peak_rss_mb"]) / lt), 3)}
    print("scaling with video length (log-log slope):", json.dumps(scaling))
    by_people = []
    if len(args.people) > 1:
        length = min(args.lengths)
        for n in sorted(args.people):
            r = _child("synthetic", length, n)
            by_people.append({"people": n, "end_to_end_s": r["end_to_end_s"], "peak_rss_mb": r["peak_rss_mb"],
                              "visibility_s": r["stages"]["visibility"]["seconds"]})
            print(f"synthetic T={length} people={n}: end-to-end {r['end_to_end_s']:6.1f} s  peak RSS "
                  f"{r['peak_rss_mb']:6.0f} MB  visibility {r['stages']['visibility']['seconds']:.2f} s")
        a, b = by_people[0], by_people[-1]
        lp = np.log(b["people"] / a["people"])
        scaling["people"] = {k.replace("_s", "").replace("_mb", "") + "_exponent": round(float(np.log(b[k] / a[k]) / lp), 3)
                             for k in ("end_to_end_s", "peak_rss_mb", "visibility_s")}
        print("scaling with people per frame (log-log slope):", json.dumps(scaling["people"]))
    if args.json:
        args.json.write_text(json.dumps({"runs": results, "by_people": by_people, "scaling": scaling}, indent=1))


if __name__ == "__main__":
    main()
