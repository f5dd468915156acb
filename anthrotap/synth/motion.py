"""Smooth random body motion for synthetic people.

Pose is a (T, J, 3) axis-angle array in Anny's ``local-ref`` parameterisation (rotation axes in
Anny's frame: X left-right, Y front-back, Z up). Each animated bone angle is a sum of a few
sinusoids with random frequencies and phases, scaled to a per-bone standard deviation that keeps
the body within plausible joint ranges; arms are lowered from Anny's T-pose around a random
mean so that dancers do not hold their arms straight out.
"""

import numpy as np

__all__ = ["BONE_ANGLE_STD", "random_pose_sequence"]

#: Standard deviation (radians) of each animated bone's angles; other bones stay at rest.
BONE_ANGLE_STD = {
    **{b: 0.10 for b in ("spine01", "spine02", "spine03", "spine04", "spine05", "neck01", "neck02", "head")},
    **{f"{b}.{s}": std for s in "LR" for b, std in (
        ("clavicle", 0.08), ("shoulder01", 0.15), ("upperarm01", 0.45), ("upperarm02", 0.15),
        ("lowerarm01", 0.45), ("lowerarm02", 0.15), ("wrist", 0.2), ("upperleg01", 0.30),
        ("upperleg02", 0.10), ("lowerleg01", 0.30), ("foot", 0.15))},
}
#: Mean lowering of the arms from the T-pose (radians, about Anny's front-back axis).
ARM_DOWN_RAD = 1.0
_N_SINES = 3
_FREQ_HZ = (0.25, 1.4)


def random_pose_sequence(bone_labels, n_frames: int, fps: float, rng: np.random.Generator,
                         speed: float = 1.0) -> np.ndarray:
    """Smooth random body pose over time.

    Parameters
    ----------
    bone_labels : sequence of str, the J bones of the body model
    n_frames : int, T
    fps : float
    rng : numpy Generator
    speed : float, scales the motion frequencies

    Returns
    -------
    body_pose : (T, J, 3) float32 axis-angle
    """
    J = len(bone_labels)
    t = np.arange(n_frames) / fps
    pose = np.zeros((n_frames, J, 3), np.float64)
    for j, label in enumerate(bone_labels):
        std = BONE_ANGLE_STD.get(label)
        if std is None:
            continue
        freq = rng.uniform(*_FREQ_HZ, size=(3, _N_SINES)) * speed
        phase = rng.uniform(0, 2 * np.pi, size=(3, _N_SINES))
        amp = rng.normal(size=(3, _N_SINES))
        amp *= std * np.sqrt(2.0 / _N_SINES)  # each sine has variance amp^2 / 2
        pose[:, j] = (amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None])).sum(-1)
        if label.startswith("upperarm01"):
            side = 1.0 if label.endswith(".L") else -1.0
            pose[:, j, 1] += side * (ARM_DOWN_RAD + rng.uniform(-0.3, 0.3))
    return pose.astype(np.float32)
