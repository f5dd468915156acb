"""Peak memory of the cached stages (the product path) on long, large videos.

Input: a synthetic scene with 3 people rendered at 1280x720 (default) to an mp4, plus its true
body parameters as a precomputed HMR file (``anthrotap-hmr-v1``, Anny), so mesh recovery is the
precomputed backend and every other stage runs as in a dataset run. ``--mesh fit`` runs the
default mesh recovery instead (BlazePose + fitting, on the scene rendered in the detector-friendly
"person" style). Made once per size under ``.cache/bench/`` (rendering 1,000 frames takes ~2 min).

For each length a fresh subprocess runs the eight stage tasks' functions (no Prefect server)
against a fresh cache and reports seconds per stage, the process's peak resident memory after
each stage (VmHWM), and cache bytes per frame. Baseline in the same run: the in-memory library
path (:func:`anthrotap.annotate.annotate_video`, frames, flows and meshes held whole) at the
lengths given by --baseline-lengths. The memory exponent is the log-log slope of peak memory
with video length.

    .venv/bin/python bench/memory.py [--lengths 100 300 1000] [--baseline-lengths 100 300] [--mesh fit]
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
sys.path.insert(0, str(ROOT))

from stages import peak_rss_mb  # noqa: E402  (bench/stages.py, next to this script)


def make_input(length: int, width: int, height: int, style: str = "texture") -> tuple[Path, Path]:
    """(video.mp4, meshes.npz) of a 3-person scene, rendered frame by frame to disk."""
    import cv2

    from anthrotap.body import load_body_model
    from anthrotap.mesh.hmr_import import HMR_FORMAT, save_hmr_npz
    from anthrotap.synth import SceneConfig, generate_scene
    from anthrotap.synth.render import SceneRenderer

    folder = ROOT / ".cache" / "bench" / (f"memory_{length}_{width}x{height}" + ("" if style == "texture" else f"_{style}"))
    video, meshes = folder / "video.mp4", folder / "meshes.npz"
    if video.is_file() and meshes.is_file():
        return video, meshes
    folder.mkdir(parents=True, exist_ok=True)
    body = load_body_model()
    scene = generate_scene(SceneConfig(n_people=3, n_frames=length, width=width, height=height, seed=41), body)
    renderer = SceneRenderer(scene, body.rest_vertices, supersample=1, style=style)
    part = folder / "video.part.mp4"
    writer = cv2.VideoWriter(str(part), cv2.VideoWriter_fourcc(*"mp4v"), scene.config.fps, (width, height))
    try:
        for t in range(length):
            writer.write(cv2.cvtColor(renderer.render(t), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
        renderer.release()
    P, T = scene.transl.shape[:2]
    p, t = (a.ravel() for a in np.meshgrid(np.arange(P), np.arange(T), indexing="ij"))
    K = scene.intrinsics
    save_hmr_npz(meshes, {"format": HMR_FORMAT, "body_model": "anny", "image_size": np.array([height, width]),
                          "intrinsics": np.array([K.fx, K.fy, K.cx, K.cy]), "frame": t, "person": p,
                          "betas": scene.phenotype[p], "global_orient": scene.global_orient[p, t],
                          "body_pose": scene.body_pose[p, t], "transl": scene.transl[p, t]})
    part.replace(video)
    return video, meshes


def _config(meshes: Path, mesh: str = "precomputed"):
    from anthrotap.annotate import AnnotateConfig

    # decode at the source size: max_side None (the default 640 would downscale 1280x720 to 640x360)
    if mesh == "fit":
        return AnnotateConfig(decode={"max_side": None})
    return AnnotateConfig(decode={"max_side": None},
                          mesh_recovery={"backend": "precomputed", "precomputed_path": str(meshes)})


def run_stages(video: Path, meshes: Path, mesh: str = "precomputed") -> dict:
    """The eight stage tasks in pipeline order, in this process, on a fresh cache."""
    from anthrotap.sources import VideoSource
    from storage import open_cache
    from tasks.stages import decode, export, filtering, mesh_recovery, metrics, optical_flow, projection, visibility

    cfg = _config(meshes, mesh)
    root = tempfile.mkdtemp(prefix="bench-memory-")
    out_root = tempfile.mkdtemp(prefix="bench-memory-out-")
    source = VideoSource(name="memory/scene", path=str(video))
    stages, refs = {}, {}
    start = time.perf_counter()

    def stage(name, fn, *args):
        t0 = time.perf_counter()
        ref = fn.fn(root, *args)
        stages[name] = {"seconds": round(time.perf_counter() - t0, 2), "peak_rss_mb": round(peak_rss_mb())}
        refs[name] = ref
        return ref

    d = stage("decode", decode, source, cfg)
    m = stage("mesh_recovery", mesh_recovery, d, cfg)
    p = stage("projection", projection, m, cfg)
    v = stage("visibility", visibility, m, p, cfg)
    fl = stage("flow", optical_flow, d, cfg)
    f = stage("filtering", filtering, p, v, fl, cfg)
    stage("metrics", metrics, d, m, p, f, cfg)
    stage("export", export, source, out_root, d, m, p, f, cfg)
    cache = open_cache(root)
    T, Hd, Wd = (int(v) for v in cache.open("decode", d.key).group["frames"].shape[:3])
    for name, ref in refs.items():
        path = cache.path(name, ref.key)
        stages[name]["cache_bytes_per_frame"] = round(sum(x.stat().st_size for x in path.rglob("*") if x.is_file()) / T)
    return {"frames": T, "decoded_size": f"{Wd}x{Hd}", "end_to_end_s": round(time.perf_counter() - start, 1),
            "peak_rss_mb": round(peak_rss_mb()), "stages": stages}


def run_in_memory(video: Path, meshes: Path, mesh: str = "precomputed") -> dict:
    """Baseline: the library path that holds frames, flows and meshes whole."""
    from anthrotap.annotate import annotate_video

    start = time.perf_counter()
    annotate_video(video, tempfile.mkdtemp(prefix="bench-memory-lib-"), _config(meshes, mesh))
    return {"end_to_end_s": round(time.perf_counter() - start, 1), "peak_rss_mb": round(peak_rss_mb())}


def _child(mode: str, length: int, width: int, height: int, mesh: str = "precomputed") -> dict:
    cmd = [sys.executable, __file__, "--child", mode, str(length), str(width), str(height), mesh]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if not line:
        raise SystemExit(f"{mode} {length}: child failed\n{proc.stderr[-3000:]}")
    return json.loads(line[0][7:])


def _exponent(rows: list[dict], key: str) -> float | None:
    if len(rows) < 2:
        return None
    a, b = rows[0], rows[-1]
    return round(float(np.log(b[key] / a[key]) / np.log(b["frames"] / a["frames"])), 3)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lengths", type=int, nargs="+", default=[100, 300, 1000])
    parser.add_argument("--baseline-lengths", type=int, nargs="*", default=[100, 300])
    parser.add_argument("--size", type=int, nargs=2, default=[1280, 720], metavar=("W", "H"))
    parser.add_argument("--json", type=Path)
    parser.add_argument("--mesh", choices=["precomputed", "fit"], default="precomputed",
                        help="mesh recovery: the scene's true meshes as precomputed results, or the default backend")
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    style = lambda mesh: "person" if mesh == "fit" else "texture"
    if args.child:
        mode, (length, width, height), mesh = args.child[0], (int(v) for v in args.child[1:4]), args.child[4]
        video, meshes = make_input(length, width, height, style(mesh))
        result = run_stages(video, meshes, mesh) if mode == "stages" else run_in_memory(video, meshes, mesh)
        print("RESULT " + json.dumps(result))
        return
    W, H = args.size
    for length in sorted(set(args.lengths) | set(args.baseline_lengths)):
        make_input(length, W, H, style(args.mesh))  # rendered once, outside the measured processes
    streamed, baseline = [], []
    for length in sorted(args.lengths):
        r = _child("stages", length, W, H, args.mesh)
        streamed.append(r)
        print(f"cached stages  T={length:5d} rendered {W}x{H}, decoded {r['decoded_size']}, 3 people, mesh {args.mesh}: "
              f"{r['end_to_end_s']:7.1f} s  peak RSS {r['peak_rss_mb']:6d} MB")
        for name, s in r["stages"].items():
            print(f"    {name:14s} {s['seconds']:8.2f} s  RSS after {s['peak_rss_mb']:6d} MB  "
                  f"cache {s['cache_bytes_per_frame']:9d} B/frame")
    for length in sorted(args.baseline_lengths):
        r = {"frames": length, **_child("memory", length, W, H, args.mesh)}
        baseline.append(r)
        print(f"in-memory path T={length:5d}: {r['end_to_end_s']:7.1f} s  peak RSS {r['peak_rss_mb']:6d} MB")
    for s in streamed:
        b = next((b for b in baseline if b["frames"] == s["frames"]), None)
        if b:
            print(f"T={s['frames']}: peak memory cached/in-memory = {s['peak_rss_mb'] / b['peak_rss_mb']:.2f}, "
                  f"time ratio {s['end_to_end_s'] / b['end_to_end_s']:.2f}")
    summary = {"memory_exponent_cached": _exponent(streamed, "peak_rss_mb"),
               "memory_exponent_in_memory": _exponent(baseline, "peak_rss_mb"),
               "time_exponent_cached": _exponent(streamed, "end_to_end_s")}
    print("scaling with video length (log-log slope):", json.dumps(summary))
    if args.json:
        args.json.write_text(json.dumps({"cached": streamed, "in_memory": baseline, **summary}, indent=1))


if __name__ == "__main__":
    main()
