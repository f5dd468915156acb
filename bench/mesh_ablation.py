"""Ablations of the default mesh recovery on synthetic scenes (renderer truth), one setting at a time.

- ``silhouettes``: the same detections fitted with the silhouette term off and at the given
  weights (and, with ``--sides``, the whole stage with masks kept at other sides); prints the
  median vertex reprojection error and the share under 4 px at the 256-px
  scale, and the seconds of mesh recovery after detection.
- ``tiles``: small tiles searched every n-th frame; prints the share of scene person-frames
  meshed, identity figures and the seconds of the whole stage (silhouettes off).
- ``exact-inputs``: the stage's own detections fitted with the fitted landmarks replaced, in turn,
  by the truth (the regressor's keypoints of the rendered body: projected for 2D, hip-centred for
  the world landmarks); prints the vertex error at 256 (median, share under 4 px, 90th
  percentile) per ``--weights-3d``: how much of the error is BlazePose's 2D, its world
  landmarks, or the fit itself.
- ``identity-steps``: the stage's steps one by one (tracking, crop re-runs, re-linking) on the
  default detections; every observation is named by the scene person whose projected regressor
  keypoints its landmarks lie nearest (mean distance under 0.15 of that person's height, else
  unnamed); prints per step the person changes along the tracks (consecutive named
  observations of one track naming different people) and, with ``--strings``, each track's
  frames (a digit: the person; ``?``: unnamed; ``-``: bridged; ``.``: not in the track).
- ``landmark-error``: the whole default stage; for each fitted person-frame matched to a scene
  person, the detection whose hip centre lies nearest the fitted body's (within a third of its
  height) stands for the landmarks the fit saw (the detection pass's: frames that only crop
  re-runs filled are compared with whatever detection is near, and left-right repairs are not
  applied). Prints medians over the confident keypoints
  (confidence >= 0.5), at the 256-px scale of the label figures (x by 256 / W, y by 256 / H):
  fitted keypoints to those landmarks (how closely the fit follows them), the landmarks to the
  true keypoints (the regressor's keypoints of the rendered body: how far off BlazePose's input
  is), and fitted to true keypoints; and the landmarks' mean vertical offset from the truth per
  keypoint (negative: higher in the image).

    .venv/bin/python bench/mesh_ablation.py silhouettes --fps 10 --scenes "1p" "2p crossing" --weights 5
    .venv/bin/python bench/mesh_ablation.py tiles --fps 10 --scenes "crowd 6 small" --every 4 8 12
    .venv/bin/python bench/mesh_ablation.py exact-inputs --fps 30 --scenes "1p" --weights-3d 0.3 0.03 --style person
    .venv/bin/python bench/mesh_ablation.py identity-steps --fps 10 --scenes "crowd 6 line-up" --strings
    .venv/bin/python bench/mesh_ablation.py landmark-error --fps 30 --scenes "1p"
"""

import argparse
import json
import sys
import time
from pathlib import Path

import copy

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mesh_recovery import SCENES  # noqa: E402  (the same scenes as bench/mesh_recovery.py)

from anthrotap.body import load_body_model  # noqa: E402
from anthrotap.camera import project  # noqa: E402
from anthrotap.mesh import MeshRecoveryConfig, recover_meshes  # noqa: E402
from anthrotap.mesh.detect import detect_people  # noqa: E402
from anthrotap.mesh.keypoints import KeypointModel  # noqa: E402
from anthrotap.mesh.landmarks import BLAZEPOSE_TO_FIT  # noqa: E402
from anthrotap.mesh.recall import recover_missed  # noqa: E402
from anthrotap.mesh.reid import relink_tracks  # noqa: E402
from anthrotap.mesh.silhouette import mask_pool  # noqa: E402
from anthrotap.mesh.track import drop_short_tracks, drop_stray_ends, track_people  # noqa: E402
from anthrotap.synth import SceneConfig, generate_scene, render_scene  # noqa: E402
from anthrotap.synth.evaluate import align_people, identity_figures, named_people  # noqa: E402


#: added to every scene's seed (``--seed-offset``; bench/mesh_recovery.py's ``--seed-offsets``)
SEED_OFFSET = 0


def _scene(body, name, fps, frames, style="person"):
    kw = dict(SCENES[name])
    kw["seed"] += SEED_OFFSET
    scene = generate_scene(SceneConfig(n_frames=frames, fps=fps, **kw), body)
    return scene, render_scene(scene, body.rest_vertices, style=style)


def _vertex_error_256(meshes, scene) -> np.ndarray:
    """Every matched vertex's 2D distance from the renderer's body, px at the 256 scale."""
    verts, tracked, matches = align_people(meshes.vertices, meshes.tracked, scene)
    return np.concatenate([np.linalg.norm(project(verts[c, tracked[c]], scene.intrinsics)[0]
                                          - project(scene.vertices[c, tracked[c]], scene.intrinsics)[0], axis=-1).ravel()
                           for _, c in matches]) * 256 / max(scene.config.width, scene.config.height)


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
            e = _vertex_error_256(m, scene)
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


def _with_truth(det, scene, km, two_d: bool, world: bool):
    """``det`` with each detection's fitted landmarks replaced by the true keypoints of the scene
    person whose hip centre is within a third of a height of its own (others left as found)."""
    P, T = scene.vertices.shape[:2]
    k3 = np.stack([km.from_vertices(scene.vertices[p]) for p in range(P)])  # (P, T, K, 3)
    k2 = project(k3.reshape(-1, 3), scene.intrinsics)[0].reshape(P, T, -1, 2)
    hip_centred = k3 - k3[:, :, [11, 12]].mean(2, keepdims=True)
    out = copy.copy(det)
    out.keypoints, out.world = det.keypoints.copy(), det.world.copy()
    for t in range(T):
        for m in range(det.count[t]):
            dist = np.linalg.norm(k2[:, t, [11, 12]].mean(1) - np.nanmean(det.keypoints[t, m, [23, 24]], 0), axis=-1)
            p = int(np.argmin(dist))
            if dist[p] > np.ptp(k2[p, t, :, 1]) / 3:
                continue
            if two_d:
                out.keypoints[t, m, BLAZEPOSE_TO_FIT] = k2[p, t]
            if world:
                out.world[t, m, BLAZEPOSE_TO_FIT] = hip_centred[p, t]
    return out


def exact_inputs(body, names, fps, frames, weights_3d, style):
    km = KeypointModel(body)
    for name in names:
        scene, video = _scene(body, name, fps, frames, style)
        config = MeshRecoveryConfig()
        masks = mask_pool(config.silhouette)
        det = detect_people(video, fps, config.detection, masks)
        det.masks = masks
        variants = {"BlazePose 2D + world (the stage)": det,
                    "exact 2D + exact world": _with_truth(det, scene, km, True, True),
                    "exact 2D, BlazePose world": _with_truth(det, scene, km, True, False),
                    "BlazePose 2D, exact world": _with_truth(det, scene, km, False, True)}
        for w in weights_3d:
            for label, d in variants.items():
                m = recover_meshes(video, fps, MeshRecoveryConfig(fitting={"weight_3d": w}), scene.intrinsics, body,
                                   detections=d)
                e = _vertex_error_256(m, scene)
                print(f"{name} {fps:g} fps, {style}, weight_3d {w:g}, {label}: vertex error @256 median "
                      f"{np.median(e):.2f}, share < 4 px {np.mean(e < 4):.3f}, p90 {np.percentile(e, 90):.2f}", flush=True)


def _person_names(tracks, scene, km) -> list[str]:
    """Per track, a string over frames: the scene person its landmarks name, ``?``, ``-`` or ``.``
    (``identity-steps`` in the module docstring)."""
    T = scene.vertices.shape[1]
    truth = np.stack([project(km.from_vertices(scene.vertices[:, t]), scene.intrinsics)[0] for t in range(T)], 1)
    named = named_people(tracks.keypoints, tracks.confidence, tracks.observed, truth)
    return ["".join(str(g) if g >= 0 else "?" if tracks.observed[p, t] else "-" if tracks.bridged[p, t] else "."
                    for t, g in enumerate(named[p])) for p in range(tracks.n_people)]


def _person_changes(names: list[str]) -> int:
    changes = 0
    for s in names:
        seq = [c for c in s if c.isdigit()]
        changes += sum(a != b for a, b in zip(seq[:-1], seq[1:]))
    return changes


def identity_steps(body, names, fps, frames, strings: bool, settings: dict):
    km = KeypointModel(body)
    config = MeshRecoveryConfig(**settings)
    for name in names:
        scene, video = _scene(body, name, fps, frames)
        masks = mask_pool(config.silhouette)
        det = detect_people(video, fps, config.detection, masks)
        tracks = track_people(det, config.tracking.model_copy(update={"min_track_frames": 2}))
        tracks, _ = drop_stray_ends(tracks, config.tracking.stray_growth, max_gap=config.tracking.max_gap)
        steps = {"tracking": tracks}
        tracks, _ = recover_missed(video, tracks, config.detection, config.recall, masks)
        steps["crop re-runs"] = tracks
        tracks, _ = relink_tracks(video, tracks, config.reid, config.recall.max_gap)
        steps["re-linking"] = drop_short_tracks(tracks, config.tracking.min_track_frames, config.tracking.min_height_px)
        named = {step: _person_names(tr, scene, km) for step, tr in steps.items()}
        print(f"{name} {fps:g} fps: person changes along tracks "
              + ", ".join(f"{step} {_person_changes(n)} ({len(n)} tracks)" for step, n in named.items()), flush=True)
        if strings:
            for step, n in named.items():
                print(f"  {step}:")
                for line in n:
                    print(f"    {line}")


def landmark_error(body, names, fps, frames):
    from anthrotap.mesh.landmarks import FIT_NAMES

    km = KeypointModel(body)
    for name in names:
        scene, video = _scene(body, name, fps, frames)
        config = MeshRecoveryConfig()
        masks = mask_pool(config.silhouette)
        det = detect_people(video, fps, config.detection, masks)
        det.masks = masks
        m = recover_meshes(video, fps, config, scene.intrinsics, body, detections=det)
        verts, tracked, matches = align_people(m.vertices, m.tracked, scene)
        scale = np.array([256.0 / scene.config.width, 256.0 / scene.config.height])
        follow, off, fit_off, dy = [], [], [], []
        for _, g in matches:  # aligned: row g is scene person g
            frames_g = np.flatnonzero(tracked[g] & (det.count > 0))
            if not len(frames_g):
                continue
            true_kp = project(km.from_vertices(scene.vertices[g, frames_g]), scene.intrinsics)[0]  # (n, K, 2)
            fitted_kp = project(km.from_vertices(np.asarray(verts[g, frames_g])), scene.intrinsics)[0]
            for t, truth, fitted in zip(frames_g, true_kp, fitted_kp):
                hips = np.nanmean(det.keypoints[t, :det.count[t]][:, [23, 24]], 1)  # (M, 2)
                dist = np.linalg.norm(hips - fitted[[11, 12]].mean(0), axis=-1)
                j = int(np.nanargmin(dist)) if np.isfinite(dist).any() else -1
                if j < 0 or dist[j] > np.ptp(fitted[:, 1]) / 3:
                    continue
                lm, sure = det.keypoints[t, j][BLAZEPOSE_TO_FIT], det.confidence[t, j][BLAZEPOSE_TO_FIT] >= 0.5
                follow.append(np.linalg.norm((fitted - lm) * scale, axis=-1)[sure])
                off.append(np.linalg.norm((lm - truth) * scale, axis=-1)[sure])
                fit_off.append(np.linalg.norm((fitted - truth) * scale, axis=-1)[sure])
                dy.append(np.where(sure, (lm[:, 1] - truth[:, 1]) * scale[1], np.nan))
        if not follow:
            print(f"{name} {fps:g} fps: no fitted person-frame matched", flush=True)
            continue
        dy = np.nanmean(np.stack(dy), 0)
        print(f"{name} {fps:g} fps ({len(follow)} person-frames): median px at 256, fitted to landmarks "
              f"{np.median(np.concatenate(follow)):.2f}, landmarks to truth {np.median(np.concatenate(off)):.2f}, "
              f"fitted to truth {np.median(np.concatenate(fit_off)):.2f}; landmarks' mean vertical offset: "
              + ", ".join(f"{n} {v:+.1f}" for n, v in zip(FIT_NAMES, dy)), flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("what", choices=["silhouettes", "tiles", "exact-inputs", "identity-steps",
                                             "landmark-error"])
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--scenes", nargs="+", default=["1p"], choices=list(SCENES))
    parser.add_argument("--weights", type=float, nargs="+", default=[5.0])
    parser.add_argument("--every", type=int, nargs="+", default=[4, 8, 12])
    parser.add_argument("--sides", type=int, nargs="*", default=[], help="silhouettes: also the whole stage with "
                        "masks kept at these sides (its own detection runs keep them)")
    parser.add_argument("--weights-3d", type=float, nargs="+", default=[0.03], help="exact-inputs: FitConfig.weight_3d values")
    parser.add_argument("--style", default="person", choices=["person", "face"], help="exact-inputs: render style")
    parser.add_argument("--strings", action="store_true", help="identity-steps: print each track's frames")
    parser.add_argument("--mesh-settings", type=json.loads, default={}, help="identity-steps: MeshRecoveryConfig "
                        "fields (JSON), e.g. '{\"recall\": {\"duplicate_distance\": null}}'")
    parser.add_argument("--seed-offset", type=int, default=0, help="added to every scene's seed")
    args = parser.parse_args()
    global SEED_OFFSET
    SEED_OFFSET = args.seed_offset
    body = load_body_model()
    if args.what == "silhouettes":
        silhouettes(body, args.scenes, args.fps, args.frames, args.weights, args.sides)
    elif args.what == "tiles":
        tiles(body, args.scenes, args.fps, args.frames, args.every)
    elif args.what == "exact-inputs":
        exact_inputs(body, args.scenes, args.fps, args.frames, args.weights_3d, args.style)
    elif args.what == "landmark-error":
        landmark_error(body, args.scenes, args.fps, args.frames)
    else:
        identity_steps(body, args.scenes, args.fps, args.frames, args.strings, args.mesh_settings)


if __name__ == "__main__":
    main()
