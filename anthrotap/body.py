"""The Anny body model (package ``anny``, Apache-2.0, CC0 assets) for batches of frames.

Representation: a person in one frame is given by a phenotype (6 values in [0, 1]: gender, age,
muscle, weight, height, proportions; the paper's beta_p, constant over a track), a body pose
(J, 3) axis-angle per bone in Anny's ``local-ref`` parameterisation (the root bone entry is
ignored), a global orientation (3,) axis-angle and a translation (3,) in the camera frame
(x right, y down, z forward, metres). Vertices come out in the camera frame, float32.

Anny's own frame is Z up with the person facing -Y; ``ANNY_TO_CAMERA`` turns it into the camera
axes so that identity orientation means upright and facing the camera.

The model is built once per process (``load_body_model``) from the compact cache under
``ANNY_CACHE_DIR`` (``.cache/anny`` in the project by default). Only the default ``anny``
topology is used: the smpl/smplx topologies download non-commercial data and are never enabled.
"""

import functools
import os
from pathlib import Path

import numpy as np
import torch

from .errors import BodyModelError

__all__ = [
    "ANNY_TO_CAMERA",
    "model_files",
    "PHENOTYPE_LABELS",
    "BodyModel",
    "load_body_model",
    "farthest_point_sampling",
    "prepare_cache",
]

#: (3, 3) rotation taking Anny's frame (Z up, facing -Y) to camera axes (y down, facing -z).
ANNY_TO_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
PHENOTYPE_LABELS = ("gender", "age", "muscle", "weight", "height", "proportions")
_PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_CACHE_DIR = _PROJECT_ROOT / ".cache" / "anny"


def _rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation; exact gradients at zero (the fitting starts there)."""
    import roma

    return roma.rotvec_to_rotmat(rotvec)


class BodyModel:
    """Batched Anny forward pass returning camera-frame vertices.

    Attributes
    ----------
    faces : (F, 3) int64
        Triangles (shared by every person and frame).
    bone_labels : tuple of str
        J bone names; index into the pose arrays.
    rest_vertices : (V, 3) float32
        Mean-phenotype rest mesh in camera axes (for vertex sampling).
    """

    def __init__(self, anny_model, device: str | torch.device = "cpu"):
        self._model = anny_model.to(device=device, dtype=torch.float32)
        self.device = torch.device(device)
        self.faces = self._model.faces.detach().cpu().numpy().astype(np.int64)
        self.bone_labels = tuple(self._model.bone_labels)
        self.n_vertices = int(self._model.template_vertices.shape[0])
        self._to_camera = torch.tensor(ANNY_TO_CAMERA, dtype=torch.float32, device=self.device)
        with torch.no_grad():
            rest = self.posed_vertices(np.zeros((1, len(self.bone_labels), 3), np.float32))
        self.rest_vertices = rest[0]

    @property
    def n_bones(self) -> int:
        return len(self.bone_labels)

    @property
    def anny(self):
        """The wrapped ``anny.Anny`` module (float32)."""
        return self._model

    def bone_index(self, label: str) -> int:
        return self.bone_labels.index(label)

    def posed_vertices_torch(
        self,
        body_pose: torch.Tensor,
        phenotype: torch.Tensor | None = None,
        global_orient: torch.Tensor | None = None,
        transl: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Differentiable forward pass.

        Parameters
        ----------
        body_pose : (B, J, 3) float32 axis-angle per bone (entry 0, the root, is ignored)
        phenotype : (B, 6) or (1, 6) float32 in [0, 1]; default 0.5 everywhere
        global_orient : (B, 3) float32 axis-angle in the camera frame; default identity
        transl : (B, 3) float32 camera-frame translation of the root; default 0

        Returns
        -------
        vertices : (B, V, 3) float32 camera frame
        """
        B, J, _ = body_pose.shape
        if J != self.n_bones:
            raise ValueError(f"body_pose: expected (B, {self.n_bones}, 3), got {tuple(body_pose.shape)}")
        pose = torch.eye(4, dtype=torch.float32, device=self.device).repeat(B, J, 1, 1)
        pose[:, 1:, :3, :3] = _rotvec_to_matrix(body_pose[:, 1:])
        if phenotype is None:
            phenotype = torch.full((1, len(PHENOTYPE_LABELS)), 0.5, device=self.device)
        out = self._model(pose_parameters=pose, phenotype_kwargs=phenotype.expand(B, -1))
        verts = out["vertices"] @ self._to_camera.T
        if global_orient is not None:
            verts = verts @ _rotvec_to_matrix(global_orient).transpose(-1, -2)
        if transl is not None:
            verts = verts + transl[:, None, :]
        return verts

    def posed_vertices(self, body_pose, phenotype=None, global_orient=None, transl=None, batch_size: int = 256) -> np.ndarray:
        """Numpy forward pass in batches (no gradients); arguments as ``posed_vertices_torch``.

        Returns
        -------
        vertices : (B, V, 3) float32 camera frame
        """
        body_pose = np.asarray(body_pose, np.float32)
        B = body_pose.shape[0]
        out = np.empty((B, self.n_vertices, 3), np.float32)

        def part(a, s):
            if a is None:
                return None
            a = np.asarray(a, np.float32)
            a = a if a.shape[0] == B else np.broadcast_to(a, (B,) + a.shape[1:])
            return torch.from_numpy(np.ascontiguousarray(a[s])).to(self.device)

        with torch.no_grad():
            for start in range(0, B, batch_size):
                s = slice(start, min(start + batch_size, B))
                out[s] = self.posed_vertices_torch(
                    part(body_pose, s), part(phenotype, s), part(global_orient, s), part(transl, s)
                ).cpu().numpy()
        return out


@functools.lru_cache(maxsize=2)
def load_body_model(device: str = "cpu") -> BodyModel:
    """Build (first call: minutes, then cached on disk) and return the Anny body model.

    The cache directory is ``$ANNY_CACHE_DIR`` or ``<project>/.cache/anny``.
    """
    cache = _cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    try:
        import anny
        from anny.paths import set_anny_cache_path

        set_anny_cache_path(cache)
        return BodyModel(anny.Anny(), device=device)
    except Exception as exc:  # anny raises many kinds; wrap them with the cache location
        raise BodyModelError(f"could not build the Anny body model (cache {cache}): {exc}") from exc


def model_files() -> list[Path]:
    """The body model's data files built at set-up (the compact Anny model data under the cache
    directory), sorted: what a pipeline stage that poses meshes reads besides the anny package."""
    return sorted(_cache_dir().rglob("build_compact_model_data_*.safetensors"))


def _cache_dir() -> Path:
    return Path(os.environ.get("ANNY_CACHE_DIR", DEFAULT_CACHE_DIR))


def prepare_cache(prune: bool = True) -> Path:
    """Build the body model once and delete the large intermediate cache files (~800 MB),
    keeping the compact model data that later starts load in about a second.

    Returns the cache directory.
    """
    load_body_model()
    cache = _cache_dir()
    if prune:
        for file in cache.rglob("*.safetensors"):
            if not file.name.startswith("build_compact_model_data_"):
                file.unlink()
    return cache


def farthest_point_sampling(points, n: int, seed: int = 0) -> np.ndarray:
    """Pick ``n`` well-spread points by greedy farthest-point sampling.

    Parameters
    ----------
    points : (V, 3) float
        E.g. the rest mesh, so that tracks cover the body surface uniformly.
    n : int
        Number of samples, 1 <= n <= V.
    seed : int
        Chooses the first point.

    Returns
    -------
    indices : (n,) int64, distinct, in selection order
    """
    pts = np.asarray(points, np.float64)
    V = pts.shape[0]
    if not 1 <= n <= V:
        raise ValueError(f"n: expected 1 <= n <= {V}, got {n}")
    chosen = np.empty(n, np.int64)
    chosen[0] = np.random.default_rng(seed).integers(V)
    dist = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for i in range(1, n):  # greedy by construction; each step is vectorised over V
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(pts - pts[chosen[i]], axis=1))
    return chosen
