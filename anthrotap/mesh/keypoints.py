"""Body-model keypoints without skinning the whole mesh (exact for linear blend skinning).

Anny's keypoint regressor is a fixed linear combination of vertices, k = sum_v W_kv x_v, and
linear blend skinning moves each vertex by a weighted sum of bone transforms,
x_v = sum_j A_vj T_j [r_v; 1]. So k = sum_j T_j c_kj with c_kj = sum_v W_kv A_vj [r_v; 1]:
per shape, the (K, J, 4) coefficients c are computed once from the few hundred rest vertices the
regressor touches, and each pose needs only the bone transforms. The fitting loop uses this.
"""

import numpy as np
import torch

from ..body import ANNY_TO_CAMERA, BodyModel, _rotvec_to_matrix
from .landmarks import FIT_NAMES

__all__ = ["KeypointModel"]


class KeypointModel:
    """Regressed keypoints (camera frame) of a :class:`BodyModel`, differentiable, fast.

    Parameters
    ----------
    body : the body model
    names : keypoint names of Anny's COCO regressor, in output order (default
        :data:`anthrotap.mesh.landmarks.FIT_NAMES`)
    """

    def __init__(self, body: BodyModel, names=FIT_NAMES, weights=None):
        import anny

        self.body = body
        model = body.anny
        if weights is None:
            self.names = tuple(names)
            regressor = anny.KeypointsRegressor.coco(model, labels=list(self.names))
            weights = regressor.regression_weights.to(torch.float32)  # (K, V) dense
        else:  # any fixed linear combinations of vertices, e.g. one-hot rows: a vertex subset
            weights = torch.as_tensor(np.asarray(weights, np.float32))
            self.names = tuple(f"point{k}" for k in range(weights.shape[0]))
        self.support = (weights.abs().sum(0) > 0).nonzero().squeeze(1)  # regressed vertices
        # skinning of the support vertices as a list of (vertex, bone, weight) entries (a few bones each)
        bone_idx = model.vertex_bone_indices[self.support]  # (Vs, slots)
        bone_w = model.vertex_bone_weights[self.support].to(torch.float32)
        used = bone_w != 0
        self._entry_vertex = torch.arange(len(self.support)).unsqueeze(1).expand_as(bone_idx)[used]
        self._entry_bone = bone_idx[used]
        self._entry_weight = weights[:, self.support][:, self._entry_vertex] * bone_w[used][None]  # (K, M)
        self._n_bones = body.n_bones
        self._regressor_weights = weights
        self._to_camera = torch.tensor(ANNY_TO_CAMERA, dtype=torch.float32)

    @classmethod
    def for_vertices(cls, body: BodyModel, vertex_ids) -> "KeypointModel":
        """The same fast path for a subset of mesh vertices (camera-frame positions, (B, len(ids), 3))."""
        ids = np.asarray(vertex_ids, np.int64)
        weights = np.zeros((len(ids), body.n_vertices), np.float32)
        weights[np.arange(len(ids)), ids] = 1.0
        return cls(body, weights=weights)

    @property
    def n_keypoints(self) -> int:
        return len(self.names)

    def shape_coefficients(self, phenotype: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-shape terms.

        Parameters
        ----------
        phenotype : (S, 6) in [0, 1]

        Returns
        -------
        coeffs : (S, K, J, 4) the c_kj above
        rest_bone_poses : (S, J, 4, 4)
        """
        model = self.body.anny
        S = phenotype.shape[0]
        blend = model._get_phenotype_blendshape_coefficients(
            phenotype, torch.zeros(S, len(model.local_change_labels)), torch.zeros(S, len(model.facial_action_labels)))
        rest = model.get_rest_model(blend)
        verts = rest["rest_vertices"][:, self.support]
        homogeneous = torch.cat([verts, torch.ones_like(verts[..., :1])], -1)
        # c[s, k, j] = sum over entries (v, j, w) of W[k, v] w [r_v; 1]
        contrib = self._entry_weight[None, :, :, None] * homogeneous[:, self._entry_vertex][:, None]  # (S, K, M, 4)
        coeffs = torch.zeros(S, self.n_keypoints, self._n_bones, 4, dtype=contrib.dtype)
        coeffs = coeffs.index_add(2, self._entry_bone, contrib)
        return coeffs, rest["rest_bone_poses"]

    def keypoints(self, body_pose, coeffs, rest_bone_poses, global_orient=None, transl=None,
                  global_rotation=None) -> torch.Tensor:
        """Camera-frame keypoints.

        Parameters
        ----------
        body_pose : (B, J, 3) axis-angle per bone (entry 0 ignored), as :class:`BodyModel`
        coeffs, rest_bone_poses : from :meth:`shape_coefficients`, already indexed to (B, ...)
            or with a leading 1 to broadcast
        global_orient : (B, 3) axis-angle, camera frame; transl : (B, 3) metres
        global_rotation : (B, 3, 3) rotation matrices instead of ``global_orient``

        Returns
        -------
        keypoints : (B, K, 3) float32 camera frame (x right, y down, z forward)
        """
        B, J, _ = body_pose.shape
        pose = torch.eye(4, dtype=torch.float32).repeat(B, J, 1, 1)
        pose[:, 1:, :3, :3] = _rotvec_to_matrix(body_pose[:, 1:])
        transforms, _ = self.body.anny.get_bone_transforms(pose, rest_bone_poses.expand(B, -1, -1, -1))
        kp = torch.einsum("bjrc,bkjc->bkr", transforms[:, :, :3, :], coeffs.expand(B, -1, -1, -1))
        kp = kp @ self._to_camera.T
        if global_orient is not None:
            global_rotation = _rotvec_to_matrix(global_orient)
        if global_rotation is not None:
            kp = kp @ global_rotation.transpose(-1, -2)
        if transl is not None:
            kp = kp + transl[:, None]
        return kp

    def from_vertices(self, vertices) -> np.ndarray:
        """(B, V, 3) posed vertices -> (B, K, 3) keypoints by the full regressor (reference path)."""
        v = torch.as_tensor(np.asarray(vertices, np.float32))
        return torch.einsum("kv,bvd->bkd", self._regressor_weights, v).numpy()

