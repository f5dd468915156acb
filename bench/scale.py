"""Scale-out: throughput of the annotate flow over many short videos with 1 vs 2 Dask worker
processes (prefect-dask LocalCluster) on this machine, both in one run, fresh caches.

Videos: rendered synthetic scenes (``person`` style so the detector fires), default backends.

    .venv/bin/python bench/scale.py [--videos 50] [--frames 16] [--json out.json]
"""

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path


def make_videos(folder: Path, n: int, frames: int) -> list[str]:
    from anthrotap.body import load_body_model
    from anthrotap.export import write_video
    from anthrotap.synth import SceneConfig, generate_scene, render_scene

    body = load_body_model()
    paths = []
    for i in range(n):
        scene = generate_scene(SceneConfig(n_people=1 + i % 2, n_frames=frames, width=320, height=180, seed=100 + i), body)
        paths.append(str(write_video(folder / f"clip{i:03d}.mp4", render_scene(scene, body.rest_vertices, style="person"), 30.0)))
    return paths


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--videos", type=int, default=50)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    from prefect.testing.utilities import prefect_test_harness

    from flows.annotate import AnnotateParameters, annotate

    work = Path(tempfile.mkdtemp(prefix="anthrotap-bench-scale-"))
    try:
        videos = make_videos(work, args.videos, args.frames)
        figures = {"videos": args.videos, "frames_per_video": args.frames}
        with prefect_test_harness(server_startup_timeout=120):
            for workers in (1, 2):
                params = AnnotateParameters(inputs=videos, output_root=str(work / f"out{workers}"),
                                            cache_root=str(work / f"cache{workers}"), workers=workers)
                t0 = time.perf_counter()
                summary = annotate(params)
                sec = time.perf_counter() - t0
                figures[f"workers_{workers}"] = {"seconds": round(sec, 1), "videos_per_min": round(60 * args.videos / sec, 2),
                                                 "done": summary["videos_done"], "failed": len(summary["failed"])}
                print(f"{workers} worker(s): {sec:.1f} s, {60 * args.videos / sec:.1f} videos/min, "
                      f"{summary['videos_done']} done, {len(summary['failed'])} failed")
        figures["speedup_2_vs_1"] = round(figures["workers_1"]["seconds"] / figures["workers_2"]["seconds"], 3)
        print(json.dumps(figures, indent=1))
        if args.json:
            args.json.write_text(json.dumps(figures, indent=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
