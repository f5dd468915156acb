"""Visibility throughput: 3 people, the full Anny mesh (41k query vertices, 82k triangles).

Compares, on the same frames in the same run:
- ``refit``: the video path (one Embree scene, BVH refitted frame to frame, 16-ray packets on
  all cores; ``anthrotap.embree_occlusion``), as the visibility stage runs it;
- ``rebuild``: embreex with a BVH built for every frame (``visible(..., backend="embree")``);
- ``torch tiled``: exact float64 Moller-Trumbore, image-plane tiles;
- ``naive``: the paper's all-pairs Moller-Trumbore (``tiles=1``), timed on a sample of rays and
  scaled to all 41k (it takes minutes per frame).
Agreement: share of vertices where refit and rebuild agree with the exact torch backend.

    .venv/bin/python bench/visibility.py [--frames 60] [--naive-rays 256]
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--exact-frames", type=int, default=6, help="frames checked against the torch backend")
    parser.add_argument("--naive-rays", type=int, default=256)
    args = parser.parse_args()

    from anthrotap.body import load_body_model
    from anthrotap.pipeline import VisibilityConfig, visibility_sequence
    from anthrotap.synth import SceneConfig, generate_scene
    from anthrotap.visibility import visible

    body = load_body_model()
    scene = generate_scene(SceneConfig(n_people=3, n_frames=args.frames, seed=31), body)
    verts, faces = scene.vertices, scene.faces
    P, T, V = verts.shape[:3]
    tracked = np.ones((P, T), bool)
    every = np.arange(V)
    print(f"{P} people x {V} vertices = {P * V} rays per frame, {P * len(faces)} triangles, {T} frames")

    start = time.perf_counter()
    refit = visibility_sequence(verts, tracked, faces, every, VisibilityConfig()).reshape(P, V, T)
    refit_s = (time.perf_counter() - start) / T

    rebuild_times, rebuild = [], []
    for t in range(T):
        t0 = time.perf_counter()
        rebuild.append(visible(verts[:, t], faces))
        rebuild_times.append(time.perf_counter() - t0)
    rebuild_s = float(np.median(rebuild_times))

    exact_frames = np.linspace(0, T - 1, min(args.exact_frames, T)).astype(int)
    torch_times, agree_refit, agree_rebuild = [], [], []
    for t in exact_frames:
        t0 = time.perf_counter()
        exact = visible(verts[:, t], faces, backend="torch")
        torch_times.append(time.perf_counter() - t0)
        agree_refit.append((refit[:, :, t] == exact).mean())
        agree_rebuild.append((rebuild[t] == exact).mean())
    torch_s = float(np.median(torch_times))

    rng = np.random.default_rng(0)
    sample = rng.choice(P * V, args.naive_rays, replace=False)
    frame = verts[:, 0].reshape(-1, 3)
    t0 = time.perf_counter()
    visible(frame[sample][None], np.zeros((0, 3), np.int64), backend="torch", tiles=1,
            extra_triangles=verts[:, 0][:, faces].reshape(-1, 3, 3))
    naive_s = (time.perf_counter() - t0) * (P * V) / args.naive_rays

    print(f"refit (video path)   {refit_s * 1e3:8.1f} ms/frame  {1 / refit_s:7.1f} frames/s  "
          f"agreement with exact {min(agree_refit):.5f} (worst frame)")
    print(f"embree rebuild       {rebuild_s * 1e3:8.1f} ms/frame  {1 / rebuild_s:7.1f} frames/s  "
          f"agreement with exact {min(agree_rebuild):.5f}")
    print(f"torch tiled (exact)  {torch_s * 1e3:8.1f} ms/frame  {1 / torch_s:7.1f} frames/s")
    print(f"naive all-pairs MT   {naive_s:8.1f} s/frame (from {args.naive_rays} rays)")
    print(f"speed-up of refit: x{rebuild_s / refit_s:.1f} vs rebuild, x{torch_s / refit_s:.1f} vs torch tiled, "
          f"x{naive_s / refit_s:.0f} vs naive")


if __name__ == "__main__":
    main()
