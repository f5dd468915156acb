"""SMPL as a body model, from a model file the user supplies (never shipped, never downloaded).

Official SMPL ``.pkl`` files hold chumpy objects, and chumpy cannot be installed here; give a
converted ``.npz`` with plain arrays instead (keys ``v_template`` (6890, 3), ``shapedirs``
(6890, 3, B), ``posedirs`` (6890, 3, 207), ``J_regressor`` (24, 6890), ``weights`` (6890, 24),
``kintree_table`` (2, 24), ``f`` (13776, 3)). It is read with ``allow_pickle=False`` and handed
to the maintained ``smplx`` library, which does the skinning.

Vertices come out in the camera frame as the HMR methods define it: SMPL's output with the
given global orientation, plus the translation.
"""

import functools
from pathlib import Path

import numpy as np
import torch

from ..errors import BodyModelError, InputError

__all__ = ["SMPL_KEYS", "SmplModel", "load_smpl_model"]

SMPL_KEYS = {"v_template": (6890, 3), "shapedirs": (6890, 3, None), "posedirs": (6890, 3, 207),
             "J_regressor": (24, 6890), "weights": (6890, 24), "kintree_table": (2, 24), "f": (13776, 3)}


def _check_arrays(path: Path, arrays: dict) -> None:
    for key, shape in SMPL_KEYS.items():
        if key not in arrays:
            raise InputError(f"{path}: SMPL model file lacks '{key}' (keys: {sorted(arrays)})")
        got = arrays[key].shape
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise InputError(f"{path}: SMPL '{key}' has shape {got}, expected {shape}")
        if arrays[key].dtype.kind == "f" and not np.isfinite(arrays[key]).all():
            raise InputError(f"{path}: SMPL '{key}' contains NaN or infinite values")


class SmplModel:
    """Batched SMPL forward pass (through ``smplx``) returning camera-frame vertices."""

    def __init__(self, path):
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: SMPL model file not found")
        if path.suffix != ".npz":
            raise InputError(f"{path}: give a converted .npz SMPL model (official .pkl files need chumpy)")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except ValueError as exc:
            raise InputError(f"{path}: not a plain-array .npz ({exc})") from exc
        _check_arrays(path, arrays)
        try:
            import smplx
            from smplx.utils import Struct
        except ImportError as exc:
            raise BodyModelError("the smplx package is not installed (pip install smplx)") from exc
        self.n_betas = int(arrays["shapedirs"].shape[-1])
        self._model = smplx.SMPL(model_path=str(path), data_struct=Struct(**arrays), num_betas=self.n_betas,
                                 create_betas=False, create_global_orient=False, create_body_pose=False,
                                 create_transl=False)
        self.faces = arrays["f"].astype(np.int64)
        self.n_vertices = 6890
        self.n_body_joints = 23

    def posed_vertices(self, body_pose, betas, global_orient, transl, batch_size: int = 256) -> np.ndarray:
        """Camera-frame vertices.

        Parameters
        ----------
        body_pose : (B, 23, 3) axis-angle; betas : (B, n_betas); global_orient : (B, 3); transl : (B, 3)

        Returns
        -------
        vertices : (B, 6890, 3) float32
        """
        body_pose = np.asarray(body_pose, np.float32).reshape(-1, 69)
        B = body_pose.shape[0]
        betas = np.broadcast_to(np.asarray(betas, np.float32), (B, self.n_betas))
        go = np.asarray(global_orient, np.float32).reshape(B, 3)
        tr = np.asarray(transl, np.float32).reshape(B, 3)
        out = np.empty((B, 6890, 3), np.float32)
        with torch.no_grad():
            for s in range(0, B, batch_size):
                e = min(B, s + batch_size)
                t = lambda a: torch.from_numpy(np.array(a[s:e], np.float32))
                res = self._model(betas=t(betas), body_pose=t(body_pose), global_orient=t(go), transl=t(tr))
                out[s:e] = res.vertices.numpy()
        return out


@functools.lru_cache(maxsize=2)
def load_smpl_model(path: str) -> SmplModel:
    return SmplModel(path)
