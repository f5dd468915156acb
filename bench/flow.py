"""Optical flow: forward+backward pairs/s at 640x360 per DIS preset (medians), and end-point
error on rendered synthetic scenes at the true motion of visible body vertices (exact ground
truth: the vertex moves from x_t to x_{t+1}; the flow at x_t should be the difference).

    .venv/bin/python bench/flow.py [--frames 40] [--repeats 3] [--json out.json]
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from anthrotap.body import load_body_model
from anthrotap.flow import FlowConfig, compute_flows
from anthrotap.pipeline import TrackConfig, sample_track_vertices
from anthrotap.sampling import bilinear_sample
from anthrotap.synth import SceneConfig, generate_scene, render_scene
from anthrotap.synth.evaluate import ground_truth_tracks

SCENES = {"2p": dict(n_people=2, seed=41), "3p camera motion": dict(n_people=3, seed=42, camera_motion=True)}


def epe(frames, truth, preset: str) -> dict:
    fwd, bwd = compute_flows(frames, FlowConfig(preset=preset))
    errors = []
    for t in range(len(fwd)):
        ok = truth.visible[:, t] & truth.visible[:, t + 1]
        if not ok.any():
            continue
        x = truth.tracks[ok, t]
        flow, inside = bilinear_sample(fwd[t], x)
        e = np.linalg.norm(flow - (truth.tracks[ok, t + 1] - x), axis=-1)[inside]
        errors.append(e)
    e = np.concatenate(errors)
    return {"epe_median": float(np.median(e)), "epe_mean": float(e.mean()), "share_over_1px": float((e > 1).mean())}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    body = load_body_model()
    ids = sample_track_vertices(body.rest_vertices, TrackConfig(vertices_per_person=400))
    scenes = {}
    for name, kw in SCENES.items():
        scene = generate_scene(SceneConfig(n_frames=args.frames, **kw), body)
        scenes[name] = (render_scene(scene, body.rest_vertices), ground_truth_tracks(scene, ids))
    rows = []
    for preset in ("ultrafast", "fast", "medium"):
        frames = next(iter(scenes.values()))[0]
        rates = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            compute_flows(frames, FlowConfig(preset=preset))
            rates.append((len(frames) - 1) / (time.perf_counter() - t0))
        row = {"preset": preset, "pairs_per_s_640x360": float(np.median(rates))}
        for name, (frames, truth) in scenes.items():
            row[name] = epe(frames, truth, preset)
        rows.append(row)
        print(f"{preset:9s} {row['pairs_per_s_640x360']:6.1f} fwd+bwd pairs/s  " + "  ".join(
            f"{n}: EPE median {row[n]['epe_median']:.3f} mean {row[n]['epe_mean']:.3f} >1px {row[n]['share_over_1px']:.3f}"
            for n in scenes))
    print("target: >= 20 pairs/s with the fast preset")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
