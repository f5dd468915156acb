"""End to end through the product path on a fresh cache: the ``annotate`` flow on a real Prefect
server (Prefect's test harness), a fresh Zarr cache, default backends, a 300-frame 640x360 clip.

"Cold" here means a cold cache in a warm process: the clips are made first, so Python, torch,
the body model and mediapipe are already loaded when the timed runs start (a fresh process adds
their start-up, ~5-10 s here, once per worker).

Inputs: the real Sports2D clip looped (ping-pong) to length (2 people, re-entering), and a
rendered 3-person scene in the detector-friendly "person" style. Prints wall time (without the
server start) and each stage's share; flow runs beside mesh recovery as in a dataset run.

    .venv/bin/python bench/cold.py [--frames 300] [--repeats 1] [--concurrency N]
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def make_clips(frames: int, folder: Path) -> dict:
    from anthrotap.body import load_body_model
    from anthrotap.export import write_video
    from anthrotap.synth import SceneConfig, generate_scene, render_scene
    from anthrotap.video import DecodeConfig, read_frames

    src, fps = read_frames(ROOT / "data" / "samples" / "sports2d_demo.mp4", DecodeConfig(max_side=640))
    loop = np.concatenate([src, src[::-1]])
    clips = {"sports2d looped (2 people)": write_video(
        folder / "sports2d.mp4", np.ascontiguousarray(np.resize(loop, (frames,) + loop.shape[1:])), fps)}
    body = load_body_model()
    scene = generate_scene(SceneConfig(n_people=3, n_frames=frames, seed=12), body)
    clips["synthetic (3 people)"] = write_video(folder / "synthetic3.mp4",
                                                render_scene(scene, body.rest_vertices, style="person"),
                                                scene.config.fps)
    return clips


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--concurrency", type=int, default=None,
                        help="AnnotateParameters.concurrency (default: the parameter's default; 1 runs the flow "
                        "after mesh recovery instead of beside it)")
    args = parser.parse_args()
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    from prefect.testing.utilities import prefect_test_harness

    from flows.annotate import AnnotateParameters, annotate

    work = Path(tempfile.mkdtemp(prefix="bench-cold-"))
    clips = make_clips(args.frames, work)
    with prefect_test_harness(server_startup_timeout=120):
        for label, clip in clips.items():
            runs = []
            for r in range(args.repeats):
                params = AnnotateParameters(inputs=[str(clip)], output_root=str(work / f"out{r}"),
                                            cache_root=str(work / f"cache-{clip.stem}-{r}"),
                                            **({"concurrency": args.concurrency} if args.concurrency else {}))
                start = time.perf_counter()
                summary = annotate(params)
                runs.append((time.perf_counter() - start, summary["videos"][0]))
            wall, video = sorted(runs, key=lambda x: x[0])[len(runs) // 2]
            shares = {s: round(v / wall, 3) for s, v in video["seconds"].items()}
            print(f"{label:28s} {args.frames} frames: fresh cache (warm process) {wall:6.1f} s (target <= 45)  tracks kept "
                  f"{video['tracks_kept']}  stage shares {shares}")


if __name__ == "__main__":
    main()
