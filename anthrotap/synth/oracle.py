"""Oracle mesh source: the true meshes of a synthetic scene with HMR-like corruption.

Corruption acts on body-model parameters, then the body model is run again, so errors stay
anatomically plausible: a static pose bias per person and bone (systematic fitting error),
per-frame pose and translation jitter (temporal noise), short bursts of gross error on one limb
(failure on fast motion), and missed frames (person not detected).
"""

from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..body import BodyModel
from .motion import BONE_ANGLE_STD
from .scene import SyntheticScene

__all__ = ["OracleConfig", "OracleMeshes", "oracle_meshes", "LIMB_BONES"]

#: Bones a gross-error burst may bend.
LIMB_BONES = tuple(f"{b}.{s}" for s in "LR" for b in ("upperarm01", "lowerarm01", "upperleg01", "lowerleg01"))


class OracleConfig(BaseModel):
    """How the oracle corrupts the true meshes (all zero: the exact meshes)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    pose_bias_rad: float = Field(0.03, ge=0, description="std of a constant per-bone angle offset")
    pose_jitter_rad: float = Field(0.01, ge=0, description="std of independent per-frame angle noise")
    transl_jitter_m: float = Field(0.003, ge=0, description="std of per-frame translation noise")
    burst_rate: float = Field(3.0, ge=0, description="expected gross-error bursts per person per 100 frames")
    burst_frames: tuple[int, int] = Field((2, 6), description="burst length range (frames)")
    burst_angle_rad: tuple[float, float] = Field((0.5, 1.0), description="extra bend of the limb during a burst")
    miss_rate: float = Field(0.02, ge=0, le=1, description="probability that a frame is missed")
    seed: int = 0

    @classmethod
    def exact(cls) -> "OracleConfig":
        return cls(pose_bias_rad=0, pose_jitter_rad=0, transl_jitter_m=0, burst_rate=0, miss_rate=0)


class OracleMeshes(NamedTuple):
    vertices: np.ndarray  #: (P, T, V, 3) float32 camera frame
    tracked: np.ndarray  #: (P, T) bool, person detected in frame t
    burst: np.ndarray  #: (P, T) bool, frame inside a gross-error burst


def oracle_meshes(scene: SyntheticScene, body: BodyModel, config: OracleConfig | None = None) -> OracleMeshes:
    """Corrupted meshes of ``scene`` as a mesh-recovery stage would deliver them."""
    config = config or OracleConfig()
    rng = np.random.default_rng(config.seed)
    P, T, J = scene.body_pose.shape[:3]
    animated = np.array([label in BONE_ANGLE_STD for label in body.bone_labels])
    pose = scene.body_pose.astype(np.float64).copy()
    pose[:, :, animated] += rng.normal(0, config.pose_bias_rad, (P, 1, animated.sum(), 3))
    pose[:, :, animated] += rng.normal(0, config.pose_jitter_rad, (P, T, animated.sum(), 3))
    transl = scene.transl + rng.normal(0, config.transl_jitter_m, scene.transl.shape)
    burst = np.zeros((P, T), bool)
    limbs = [body.bone_index(b) for b in LIMB_BONES]
    for p in range(P):
        for _ in range(rng.poisson(config.burst_rate * T / 100.0)):
            length = int(rng.integers(config.burst_frames[0], config.burst_frames[1] + 1))
            start = int(rng.integers(0, max(T - length, 1)))
            bone = limbs[int(rng.integers(len(limbs)))]
            axis = rng.normal(size=3)
            angle = rng.uniform(*config.burst_angle_rad)
            pose[p, start:start + length, bone] += angle * axis / np.linalg.norm(axis)
            burst[p, start:start + length] = True
    tracked = rng.uniform(size=(P, T)) >= config.miss_rate
    verts = np.empty_like(scene.vertices)
    for p in range(P):
        verts[p] = body.posed_vertices(pose[p].astype(np.float32), scene.phenotype[p:p + 1],
                                       scene.global_orient[p], transl[p].astype(np.float32))
    return OracleMeshes(verts, tracked, burst)
