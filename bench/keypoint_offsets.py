"""Where BlazePose puts its landmarks on a body, against Anny's COCO keypoint regressor: the
per-keypoint offsets :data:`anthrotap.mesh.landmarks.BLAZEPOSE_OFFSETS_M` (what the fit's keypoint
model adds, ``FitConfig.keypoint_offsets``) are measured by this script.

Referee: rendered scenes (``anthrotap.synth``, "person" style, 640x360) whose bodies are known
exactly. BlazePose runs on the renders (the default LiteRT pass); each detection is matched to
the rendered person whose regressed keypoints it lies nearest. Per keypoint k, an offset o_k (m,
Anny's rest frame) rides on the bone that carries most of the keypoint's skinning weight; the
offsets minimise the Huber 2D error (per cent of the person's image height) of the confident
landmarks (visibility > 0.5). Left and right offsets are tied (mirrored across the body's
sagittal plane). Three disjoint seed sets:

- fit: 12 one-person and 6 two-person scenes (seeds 100-111, 200-205);
- select: 6 one-person and 3 two-person scenes (seeds 300-305, 400-402): a keypoint (a left-right
  pair: the mean of the two) keeps its offset only where it lowers the median error here (else 0);
- held out: the report's last table; none of these seeds is a scene of ``bench/mesh_recovery.py``.

Prints a table per keypoint and the Python literal to paste into ``landmarks.py``:

    .venv/bin/python bench/keypoint_offsets.py [--frames 60]
"""

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from anthrotap.body import ANNY_TO_CAMERA, _rotvec_to_matrix, load_body_model  # noqa: E402
from anthrotap.camera import project  # noqa: E402
from anthrotap.mesh.detect import DetectionConfig, detect_people  # noqa: E402
from anthrotap.mesh.keypoints import KeypointModel  # noqa: E402
from anthrotap.mesh.landmarks import BLAZEPOSE_TO_FIT, FIT_NAMES  # noqa: E402
from anthrotap.synth import SceneConfig, generate_scene, render_scene  # noqa: E402

SETS = {"fit": [(1, s) for s in range(100, 112)] + [(2, s) for s in range(200, 206)],
        "select": [(1, s) for s in range(300, 306)] + [(2, s) for s in range(400, 403)],
        "held out": [(1, s) for s in range(500, 506)] + [(2, s) for s in range(600, 603)]}


def observations(body, km, scenes, frames: int) -> dict:
    """Per detection matched to a rendered person: its pose parameters and BlazePose's landmarks."""
    rows = []
    for n_people, seed in scenes:
        scene = generate_scene(SceneConfig(n_people=n_people, n_frames=frames, fps=30, seed=seed), body)
        det = detect_people(render_scene(scene, body.rest_vertices, style="person"), 30.0, DetectionConfig())
        for p in range(n_people):
            truth, _ = project(km.from_vertices(scene.vertices[p]), scene.intrinsics)  # (T, K, 2)
            verts, _ = project(scene.vertices[p], scene.intrinsics)
            height = verts[..., 1].max(1) - verts[..., 1].min(1)
            for t in range(frames):
                if det.count[t] == 0:
                    continue
                found = det.keypoints[t][:, BLAZEPOSE_TO_FIT]  # (M, K, 2)
                dist = np.linalg.norm(found - truth[t][None], axis=-1)  # (M, K), NaN in the padding
                real = np.isfinite(dist).any(-1)
                dist = np.full(len(dist), np.inf)
                dist[real] = np.nanmedian(np.linalg.norm(found[real] - truth[t][None], axis=-1), -1)
                m = int(np.argmin(dist))
                if dist[m] < 0.1 * height[t]:
                    rows.append((scene.body_pose[p, t], scene.phenotype[p], scene.global_orient[p, t], scene.transl[p, t],
                                 found[m], det.confidence[t, m][BLAZEPOSE_TO_FIT], height[t]))
    K = scene.intrinsics
    cols = [torch.as_tensor(np.stack([r[i] for r in rows]).astype(np.float32)) for i in range(7)]
    with torch.no_grad():
        coeffs, rbp = km.shape_coefficients(cols[1])
        transforms = km.bone_transforms(cols[0], rbp)
        kp = km.points(transforms, coeffs, global_orient=cols[2], transl=cols[3], shape_index=torch.arange(len(rows)))
    return dict(transforms=transforms, kp=kp, orient=_rotvec_to_matrix(cols[2]), xy=cols[4], conf=cols[5],
                height=cols[6], K=K, n=len(rows))


def errors(obs: dict, offsets: torch.Tensor, bone: torch.Tensor) -> torch.Tensor:
    """(N, K) 2D error, per cent of the person's height, with ``offsets`` (K, 3) on ``bone`` (K,)."""
    to_camera = torch.tensor(ANNY_TO_CAMERA, dtype=torch.float32)
    moved = torch.einsum("nkij,kj->nki", obs["transforms"][:, bone, :3, :3], offsets) @ to_camera.T
    p = obs["kp"] + moved @ obs["orient"].transpose(-1, -2)
    K = obs["K"]
    xy = torch.stack([K.fx * p[..., 0] / p[..., 2] + K.cx, K.fy * p[..., 1] / p[..., 2] + K.cy], -1)
    return (xy - obs["xy"]).norm(dim=-1) / obs["height"][:, None] * 100


def mirrored(offsets: torch.Tensor) -> torch.Tensor:
    """Left and right offsets tied: each the mean of itself and its mirror's reflection (x -> -x)."""
    flip = [FIT_NAMES.index(n.replace("left", "#").replace("right", "left").replace("#", "right")) for n in FIT_NAMES]
    reflect = torch.tensor([-1.0, 1.0, 1.0])
    return (offsets + offsets[flip] * reflect) / 2


def medians(err: torch.Tensor, confident: torch.Tensor) -> np.ndarray:
    return np.array([float(err[confident[:, k], k].median()) if confident[:, k].any() else np.nan
                     for k in range(err.shape[1])])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args()
    body = load_body_model()
    km = KeypointModel(body)
    bone = KeypointModel.offset_bones(body)
    print("offset bones:", ", ".join(f"{n} {body.bone_labels[int(b)]}" for n, b in zip(FIT_NAMES, bone)))
    obs = {name: observations(body, km, scenes, args.frames) for name, scenes in SETS.items()}
    print("matched detections:", {k: v["n"] for k, v in obs.items()})
    fit = obs["fit"]
    free = torch.zeros(len(FIT_NAMES), 3, requires_grad=True)
    opt = torch.optim.Adam([free], lr=0.002)
    confident = {k: v["conf"] > 0.5 for k, v in obs.items()}
    w = confident["fit"].float()
    for _ in range(800):
        opt.zero_grad()
        e = errors(fit, mirrored(free), bone)
        loss = (torch.where(e < 2, 0.5 * e ** 2, 2 * (e - 1)) * w).sum() / w.sum()
        loss.backward()
        opt.step()
    with torch.no_grad():
        offsets = mirrored(free)
        zero = torch.zeros_like(offsets)
        before = medians(errors(obs["select"], zero, bone), confident["select"])
        after = medians(errors(obs["select"], offsets, bone), confident["select"])
        twin = [FIT_NAMES.index(n.replace("left", "#").replace("right", "left").replace("#", "right")) for n in FIT_NAMES]
        keep = torch.as_tensor(after + after[twin] < before + before[twin])  # a left-right pair is kept or dropped together
        chosen = torch.where(keep[:, None], offsets, zero)
        held_before = errors(obs["held out"], zero, bone)
        held_after = errors(obs["held out"], chosen, bone)
    print("\n| keypoint | offset (cm, Anny rest frame: x left, y back, z up) | select: median before -> after (% height) | kept | "
          "held out: before -> after |")
    print("|---|---|---|---|---|")
    hb, ha = medians(held_before, confident["held out"]), medians(held_after, confident["held out"])
    for k, name in enumerate(FIT_NAMES):
        o = (100 * offsets[k]).numpy()
        print(f"| {name} | {o[0]:.1f}, {o[1]:.1f}, {o[2]:.1f} | {before[k]:.2f} -> {after[k]:.2f} | "
              f"{'yes' if keep[k] else 'no'} | {hb[k]:.2f} -> {ha[k]:.2f} |")
    c = confident["held out"]
    print(f"\nheld out, all confident landmarks: median {float(held_before[c].median()):.3f} -> "
          f"{float(held_after[c].median()):.3f} % of height; mean {float(held_before[c].mean()):.3f} -> "
          f"{float(held_after[c].mean()):.3f}")
    print("\nBLAZEPOSE_OFFSETS_M = {")
    for k, name in enumerate(FIT_NAMES):
        if keep[k]:
            x, y, z = (round(float(v), 4) for v in chosen[k])
            print(f'    "{name}": ({x}, {y}, {z}),')
    print("}")


if __name__ == "__main__":
    main()
