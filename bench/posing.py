"""Posing only the vertices a stage reads: :meth:`PosedVertices.subset` (linear blend skinning of
those vertices, :func:`anthrotap.mesh.keypoints.skin_vertices`) against posing the whole Anny
mesh window by window and indexing it (what the projection stage and the mesh overlay did
before), in one run: seconds (medians of ``--repeats``), their ratio, and the largest difference.

Inputs: random poses, shapes, turns of P people over T frames (90% of person-frames tracked);
300 farthest-point track vertices per person (the projection stage) and 1,500 evenly picked
vertices (the mesh overlay). Warm process and body model.

    .venv/bin/python bench/posing.py [--people 3] [--frames 300] [--repeats 3]
"""

import argparse
import json
import time

import numpy as np

from anthrotap.body import load_body_model
from anthrotap.mesh.posed_vertices import PosedVertices
from anthrotap.pipeline import TrackConfig, sample_track_vertices


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--people", type=int, default=3)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    body = load_body_model()
    P, T, J = args.people, args.frames, body.n_bones
    rng = np.random.default_rng(0)
    pose = rng.normal(0, 0.3, (P, T, J, 3)).astype(np.float32)
    shape = rng.uniform(0, 1, (P, 6)).astype(np.float32)
    orient = rng.normal(0, 1, (P, T, 3)).astype(np.float32)
    transl = np.tile(np.float32([0, 0, 4]), (P, T, 1))
    tracked = rng.random((P, T)) < 0.9
    sets = {"300 track vertices (projection)": sample_track_vertices(body.rest_vertices, TrackConfig()),
            "1500 vertices (mesh overlay)": np.linspace(0, body.n_vertices - 1, 1500).astype(np.int64)}
    report = {"people": P, "frames": T, "person_frames": int(tracked.sum())}
    for name, ids in sets.items():
        whole, part = [], []
        for _ in range(args.repeats):
            lazy = PosedVertices(body, pose, shape, orient, transl, tracked)
            t0 = time.perf_counter()
            a = np.empty((P, T, len(ids), 3), np.float32)
            for t0w, t1w, block in lazy.windows():
                a[:, t0w:t1w] = block[:, :, ids]
            whole.append(time.perf_counter() - t0)
            lazy = PosedVertices(body, pose, shape, orient, transl, tracked)
            t0 = time.perf_counter()
            b = lazy.subset(ids)
            part.append(time.perf_counter() - t0)
        w, s = float(np.median(whole)), float(np.median(part))
        report[name] = {"whole_mesh_s": round(w, 3), "subset_s": round(s, 3), "speed_up": round(w / s, 1),
                        "max_abs_difference_m": float(np.nanmax(np.abs(a - b)))}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
