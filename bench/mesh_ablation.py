"""Ablations of the default mesh recovery on synthetic scenes (renderer truth), one setting at a time.

- ``silhouettes``: the same detections fitted with the silhouette term off and at the given
  weights (and, with ``--sides``, the whole stage with masks kept at other sides); prints the
  median vertex reprojection error and the share under 4 px at the 256-px
  scale, and the seconds of mesh recovery after detection.
- ``tiles``: small tiles searched every n-th frame; prints the share of scene person-frames
  meshed, identity figures and the seconds of the whole stage (silhouettes off).

    .venv/bin/python bench/mesh_ablation.py silhouettes --fps 10 --scenes "1p" "2p crossing" --weights 5
    .venv/bin/python bench/mesh_ablation.py tiles --fps 10 --scenes "crowd 6 small" --every 4 8 12
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mesh_recovery import SCENES  # noqa: E402  (the same scenes as bench/mesh_recovery.py)

from anthrotap.body import load_body_model  # noqa: E402
from anthrotap.camera import project  # noqa: E402
from anthrotap.mesh import MeshRecoveryConfig, recover_meshes  # noqa: E402
from anthrotap.mesh.detect import detect_people  # noqa: E402
from anthrotap.mesh.keypoints import KeypointModel  # noqa: E402
from anthrotap.synth import SceneConfig, generate_scene, render_scene  # noqa: E402
from anthrotap.synth.evaluate import align_people, identity_figures  # noqa: E402


def _scene(body, name, fps, frames):
    scene = generate_scene(SceneConfig(n_frames=frames, fps=fps, **SCENES[name]), body)
    return scene, render_scene(scene, body.rest_vertices, style="person")


def silhouettes(body, names, fps, frames, weights, sides=()):
    for name in names:
        scene, video = _scene(body, name, fps, frames)
        det = detect_people(video, fps)
        variants = {"off": {"silhouette": {"enabled": False}}}
        variants.update({f"weight {w:g}": {"silhouette": {"weight": w}} for w in weights})
        # a mask side other than the default: the whole stage, whose detection runs keep the masks at that side
        variants.update({f"side {s} (own detections)": {"silhouette": {"side": s}} for s in sides})
        for label, settings in variants.items():
            t0 = time.perf_counter()
            shared = None if "own detections" in label else det
            m = recover_meshes(video, fps, MeshRecoveryConfig(**settings), scene.intrinsics, body, detections=shared)
            seconds = time.perf_counter() - t0
            verts, tracked, matches = align_people(m.vertices, m.tracked, scene)
            e = np.concatenate([np.linalg.norm(project(verts[c, tracked[c]], scene.intrinsics)[0]
                                               - project(scene.vertices[c, tracked[c]], scene.intrinsics)[0], axis=-1).ravel()
                                for _, c in matches]) * 256 / max(scene.config.width, scene.config.height)
            print(f"{name} {fps:g} fps, silhouettes {label}: vertex error @256 median {np.median(e):.2f}, "
                  f"share < 4 px {np.mean(e < 4):.3f}, masks {m.stats['silhouette_frames']}, {seconds:.1f} s", flush=True)


def tiles(body, names, fps, frames, every):
    km = KeypointModel(body)
    for name in names:
        scene, video = _scene(body, name, fps, frames)
        for n in every:
            t0 = time.perf_counter()
            m = recover_meshes(video, fps, MeshRecoveryConfig(detection={"small_tile_every": n},
                                                             silhouette={"enabled": False}), scene.intrinsics, body)
            seconds = time.perf_counter() - t0
            f = identity_figures(m.vertices, m.tracked, scene, km.from_vertices)
            print(f"{name} {fps:g} fps, small tiles every {n}: meshed {f['meshed_share']:.3f}, ID switches "
                  f"{f['identity_switches']}, tracks per person {f['tracks_per_person']}, {seconds:.1f} s", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("what", choices=["silhouettes", "tiles"])
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--scenes", nargs="+", default=["1p"], choices=list(SCENES))
    parser.add_argument("--weights", type=float, nargs="+", default=[5.0])
    parser.add_argument("--every", type=int, nargs="+", default=[4, 8, 12])
    parser.add_argument("--sides", type=int, nargs="*", default=[], help="silhouettes: also the whole stage with "
                        "masks kept at these sides (its own detection runs keep them)")
    args = parser.parse_args()
    body = load_body_model()
    if args.what == "silhouettes":
        silhouettes(body, args.scenes, args.fps, args.frames, args.weights, args.sides)
    else:
        tiles(body, args.scenes, args.fps, args.frames, args.every)


if __name__ == "__main__":
    main()
