"""Body-model keypoints without skinning the whole mesh (exact for linear blend skinning).

Anny's keypoint regressor is a fixed linear combination of vertices, k = sum_v W_kv x_v, and
linear blend skinning moves each vertex by a weighted sum of bone transforms,
x_v = sum_j A_vj T_j [r_v; 1]. So k = sum_j T_j c_kj with c_kj = sum_v W_kv A_vj [r_v; 1]:
per shape, the (K, J, 4) coefficients c are computed once from the rest vertices the regressor
touches (8,519 for the 21 fitted keypoints; c is one sparse (K J, V) matrix of the W_kv A_vj, about
38,000 entries, times those vertices), and each pose needs only the bone transforms. The fitting
loop uses this.

**Pruned chain** (``active_bones``): the fit poses 35 of Anny's 104 bones; the others stay at their
reference pose. A bone j that is not posed moves rigidly with its nearest posed ancestor a (or the
root): with W the posed bone poses and T = W P^-1 the skinning transforms (W0, T0 at zero pose),
T_j = W_a W0_a^-1 T0_j, so its coefficients fold into a's: c'_a = W0_a^-1 sum_j T0_j c_j over the
bones j carried by a (a itself included), and k = sum_a W_a c'_a over posed bones only. The posed
bones form a smaller chain, W_c = W_a E_c D'_c with the per-shape constant E_c = W0_a^-1 W0_c and
D'_c = U_c^T D_c U_c (the delta rotation D_c in Anny's 'local-ref' axes, U_c the reference
orientation). Exact (the same numbers up to float32 rounding) and several times cheaper per step
than Anny's 104-bone chain (fitting on exact keypoints 28 -> 106 person-frames/s,
``bench/mesh_recovery.py --part speed``).
"""

import numpy as np
import torch

from ..body import ANNY_TO_CAMERA, BodyModel, _rotvec_to_matrix
from .landmarks import FIT_NAMES

__all__ = ["KeypointModel", "rest_model", "skin_vertices"]

_TO_CAMERA = torch.tensor(ANNY_TO_CAMERA, dtype=torch.float32)  # Anny's axes -> camera axes


class KeypointModel:
    """Regressed keypoints (camera frame) of a :class:`BodyModel`, differentiable, fast.

    Parameters
    ----------
    body : the body model
    names : keypoint names of Anny's COCO regressor, in output order (default
        :data:`anthrotap.mesh.landmarks.FIT_NAMES`)
    offsets : {name: (x, y, z)} metres in Anny's rest frame (x to the body's left, y backwards, z
        up), optional: keypoint ``name`` is moved by this offset, carried by the bone with most of
        its skinning weight (:meth:`offset_bones`), so that it follows the body like the regressed
        point. Used for where BlazePose puts a landmark against Anny's regressor
        (:data:`~anthrotap.mesh.landmarks.BLAZEPOSE_OFFSETS_M`). Applies to :meth:`keypoints` and
        :meth:`points`; :meth:`from_vertices` stays the plain regressor.
    """

    def __init__(self, body: BodyModel, names=FIT_NAMES, weights=None, active_bones=None, offsets=None):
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
        entry_vertex = torch.arange(len(self.support)).unsqueeze(1).expand_as(bone_idx)[used]
        entry_bone = bone_idx[used]
        entry_weight = weights[:, self.support][:, entry_vertex] * bone_w[used][None]  # (K, M)
        self._n_bones = body.n_bones
        # the sum as one sparse (K J, Vs) matrix: row k J + j, column v holds W_kv A_vj (a few per
        # cent of its entries are non-zero); c = this matrix times the rest vertices [r_v; 1]
        k_of, m_of = entry_weight.nonzero(as_tuple=True)
        self._coefficient_matrix = torch.sparse_coo_tensor(
            torch.stack([k_of * self._n_bones + entry_bone[m_of], entry_vertex[m_of]]),
            entry_weight[k_of, m_of], (len(self.names) * self._n_bones, len(self.support)),
            check_invariants=True).coalesce()
        self._regressor_weights = weights
        self.active_bones = None if active_bones is None else tuple(int(b) for b in active_bones)
        self._offsets = None
        if offsets:
            unknown = sorted(set(offsets) - set(self.names))
            if unknown:
                raise ValueError(f"offsets: no keypoint named {unknown}")
            bones = self._dominant_bones()
            table = torch.zeros(1, self.n_keypoints, self._n_bones, 4)
            for name, xyz in offsets.items():
                k = self.names.index(name)
                table[0, k, bones[k], :3] = torch.as_tensor(xyz, dtype=torch.float32)
            self._offsets = table  # added to the coefficients: T_j [o; 0] = the offset posed with bone j
        if self.active_bones is not None:
            self._prune(model)

    def _dominant_bones(self) -> torch.Tensor:
        """(K,) the bone with most of each keypoint's skinning weight (regressor weight x skinning weight;
        the same for every shape)."""
        weight = torch.sparse.sum(self._coefficient_matrix, dim=1).to_dense().reshape(self.n_keypoints, self._n_bones)
        return weight.argmax(1)

    @classmethod
    def offset_bones(cls, body: BodyModel, names=FIT_NAMES) -> torch.Tensor:
        """(K,) bone index that carries each keypoint's offset (see ``offsets``)."""
        return cls(body, names)._dominant_bones()

    def _prune(self, model) -> None:
        """Index tables of the pruned chain (see the module docstring)."""
        parents = [-1] + [int(p) for p in model.kinematic_chain_indices[3, 1:]]
        active = set(self.active_bones)
        if 0 in active or len(active) != len(self.active_bones) or not active <= set(range(1, self._n_bones)):
            raise ValueError(f"active_bones: distinct bone indices in 1..{self._n_bones - 1} (not the root)")

        def depth(b):
            return 0 if b == 0 else 1 + depth(parents[b])

        kept = [0] + sorted(active, key=lambda b: (depth(b), b))  # parents before children
        slot = {b: i for i, b in enumerate(kept)}

        def carrier(b):  # nearest kept bone at or above b
            while b not in slot:
                b = parents[b]
            return b

        self._kept = torch.tensor(kept)
        self._kept_parent = torch.tensor([0] + [slot[carrier(parents[b])] for b in kept[1:]])  # slot of a(c)
        self._carrier = torch.tensor([slot[carrier(b)] for b in range(self._n_bones)])  # bone -> slot
        # depth levels of the pruned chain (slots whose carrier-parent lies in an earlier level)
        level_of = [0] * len(kept)
        for i in range(1, len(kept)):
            level_of[i] = level_of[int(self._kept_parent[i])] + 1
        self._levels = [torch.tensor([i for i in range(len(kept)) if level_of[i] == lv]) for lv in range(1, max(level_of) + 1)]
        # a slot's parent always lies in the level before its own: each level is posed from the
        # previous level's poses alone (no copy of the whole chain per level), then the levels
        # are put back in slot order
        where = {0: 0}
        for level in self._levels:
            where.update({int(s): j for j, s in enumerate(level)})
        self._parent_in_level = [torch.tensor([where[int(self._kept_parent[s])] for s in level]) for level in self._levels]
        level_order = torch.cat([torch.tensor([0])] + self._levels)
        self._slot_order = torch.empty_like(level_order)
        self._slot_order[level_order] = torch.arange(len(level_order))
        self._ref_orient = model.reference_bone_orientations.to(torch.float32)[self._kept[1:]]  # (A, 3, 3)
        self._input_order = torch.tensor([self.active_bones.index(b) for b in kept[1:]])  # caller's order -> slots

    @classmethod
    def for_vertices(cls, body: BodyModel, vertex_ids, active_bones=None) -> "KeypointModel":
        """The same fast path for a subset of mesh vertices (camera-frame positions, (B, len(ids), 3))."""
        ids = np.asarray(vertex_ids, np.int64)
        weights = np.zeros((len(ids), body.n_vertices), np.float32)
        weights[np.arange(len(ids)), ids] = 1.0
        return cls(body, weights=weights, active_bones=active_bones)

    @property
    def n_keypoints(self) -> int:
        return len(self.names)

    def rest_model(self, phenotype: torch.Tensor) -> dict:
        """Anny's rest model of each shape (S, 6) -> {"rest_vertices", "rest_bone_poses", ...}:
        the costly part of :meth:`shape_coefficients`, shareable between models of one body."""
        return rest_model(self.body, phenotype)

    def shape_coefficients(self, phenotype: torch.Tensor, rest: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-shape terms.

        Parameters
        ----------
        phenotype : (S, 6) in [0, 1]
        rest : :meth:`rest_model` of ``phenotype`` when already computed (by a model of the same body)

        Returns
        -------
        coeffs : (S, K, J, 4) the c_kj above; with ``active_bones``, (S, K, A + 1, 4) folded onto
            the root and the A posed bones
        rest_bone_poses : (S, J, 4, 4); with ``active_bones``, the chain constants E (S, A + 1, 4, 4)
        """
        S = phenotype.shape[0]
        rest = self.rest_model(phenotype) if rest is None else rest
        verts = rest["rest_vertices"][:, self.support]
        homogeneous = torch.cat([verts, torch.ones_like(verts[..., :1])], -1)  # (S, Vs, 4)
        # c[s, k, j] = sum_v W[k, v] A[v, j] [r_v; 1]: one sparse product for every shape at once
        Vs = homogeneous.shape[1]
        coeffs = torch.sparse.mm(self._coefficient_matrix, homogeneous.permute(1, 0, 2).reshape(Vs, S * 4))
        coeffs = coeffs.reshape(self.n_keypoints, self._n_bones, S, 4).permute(2, 0, 1, 3)
        if self._offsets is not None:
            coeffs = coeffs + self._offsets
        if self.active_bones is None:
            return coeffs, rest["rest_bone_poses"]
        return self._fold(coeffs, rest["rest_bone_poses"])

    def _fold(self, coeffs, rest_bone_poses):
        """Full-chain coefficients -> pruned ones and the chain constants (module docstring)."""
        S, J = rest_bone_poses.shape[:2]
        zero = torch.eye(4, dtype=torch.float32).repeat(S, J, 1, 1)
        T0, W0 = self.body.anny.get_bone_transforms(zero, rest_bone_poses)  # (S, J, 4, 4) each
        carried = torch.einsum("sjrc,skjc->skjr", T0, coeffs)  # T0_j c_kj, (S, K, J, 4)
        n_kept = len(self._kept)
        summed = torch.zeros(S, coeffs.shape[1], n_kept, 4, dtype=coeffs.dtype).index_add(2, self._carrier, carried)
        W0_inv = torch.linalg.inv(W0[:, self._kept])  # (S, A + 1, 4, 4)
        folded = torch.einsum("sarc,skac->skar", W0_inv, summed)
        E = W0_inv[:, self._kept_parent] @ W0[:, self._kept]  # (S, A + 1, 4, 4); slot 0: the root's own W0
        E[:, 0] = W0[:, 0]
        return folded, E

    def keypoints(self, body_pose, coeffs, rest_bone_poses, global_orient=None, transl=None,
                  global_rotation=None, shape_index=None) -> torch.Tensor:
        """Camera-frame keypoints.

        Parameters
        ----------
        body_pose : (B, J, 3) axis-angle per bone (entry 0 ignored), as :class:`BodyModel`; with
            ``active_bones``, (B, A, 3) for those bones in the order given (the others at rest)
        coeffs, rest_bone_poses : from :meth:`shape_coefficients`, already indexed to (B, ...)
            or with a leading 1 to broadcast
        global_orient : (B, 3) axis-angle, camera frame; transl : (B, 3) metres
        global_rotation : (B, 3, 3) rotation matrices instead of ``global_orient``
        shape_index : as :meth:`points` (``rest_bone_poses`` then indexed per row by the caller)

        Returns
        -------
        keypoints : (B, K, 3) float32 camera frame (x right, y down, z forward)
        """
        transforms = self.bone_transforms(body_pose, rest_bone_poses)
        return self.points(transforms, coeffs, global_orient, transl, global_rotation, shape_index)

    def bone_transforms(self, body_pose, rest_bone_poses) -> torch.Tensor:
        """(B, J', 4, 4) what :meth:`points` combines: the skinning transforms of all bones, or with
        ``active_bones`` the posed poses of the root and active bones. Models with the same
        ``active_bones`` share them (keypoints and a vertex subset posed once)."""
        B = body_pose.shape[0]
        if self.active_bones is not None:
            return self._pruned_poses(body_pose, rest_bone_poses.expand(B, -1, -1, -1))
        return _skinning_transforms(self.body, body_pose, rest_bone_poses)

    def points(self, transforms, coeffs, global_orient=None, transl=None, global_rotation=None,
               shape_index=None) -> torch.Tensor:
        """(B, K, 3) camera-frame points from :meth:`bone_transforms` and this model's coefficients
        (arguments as :meth:`keypoints`).

        shape_index : (B,) int, optional: row b uses shape ``shape_index[b]`` of ``coeffs`` (S, K,
            J', 4), as ``coeffs[shape_index]`` would give but without that (B, K, J', 4) copy: one
            matrix product per shape. A ``coeffs`` with a leading 1 is shared by every row the same way.
        """
        B = transforms.shape[0]
        if shape_index is None and coeffs.shape[0] == 1 and B > 1:
            shape_index = torch.zeros(B, dtype=torch.long)
        if shape_index is None:
            kp = torch.einsum("bjrc,bkjc->bkr", transforms[:, :, :3, :], coeffs.expand(B, -1, -1, -1))
        else:
            kp = self._points_by_shape(transforms, coeffs, torch.as_tensor(shape_index))
        return _placed(kp, global_orient, transl, global_rotation)

    @staticmethod
    def _points_by_shape(transforms, coeffs, shape_index) -> torch.Tensor:
        """sum_jc T[b, j, r, c] coeffs[shape_index[b], k, j, c] -> (B, K, 3), one GEMM per shape."""
        B, J = transforms.shape[:2]
        S, K = coeffs.shape[:2]
        order = None
        if B > 1 and bool((shape_index[1:] < shape_index[:-1]).any()):  # group the rows by shape
            order = torch.argsort(shape_index, stable=True)
            transforms, shape_index = transforms[order], shape_index[order]
        rows = transforms[:, :, :3, :].permute(0, 2, 1, 3).reshape(B, 3, J * 4)
        flat = coeffs.reshape(S, K, J * 4)
        parts, start = [], 0
        for s, n in enumerate(torch.bincount(shape_index, minlength=S).tolist()):
            if n:
                parts.append((rows[start:start + n].reshape(n * 3, J * 4) @ flat[s].T).reshape(n, 3, K))
                start += n
        kp = torch.cat(parts).transpose(1, 2)
        if order is not None:
            kp = kp[torch.argsort(order)]
        return kp

    def _pruned_poses(self, active_pose, E):
        """(B, A, 3) axis-angle of the active bones, E (B, A + 1, 4, 4) -> posed bone poses W
        (B, A + 1, 4, 4) of the root and the active bones (in ``_kept`` order)."""
        B, A, _ = active_pose.shape
        if A != len(self._kept) - 1:
            raise ValueError(f"body_pose: expected (B, {len(self._kept) - 1}, 3) for the active bones, got "
                             f"{tuple(active_pose.shape)}")
        U = self._ref_orient
        D = U.transpose(-1, -2) @ _rotvec_to_matrix(active_pose[:, self._input_order]) @ U  # 'local-ref' axes
        local = torch.cat([E[:, 1:, :, :3] @ D, E[:, 1:, :, 3:]], -1)  # E_c D'_c, (B, A, 4, 4)
        posed = [E[:, :1]]  # per depth of the pruned chain, its slots' poses (parents one level up)
        for level, parent in zip(self._levels, self._parent_in_level):
            # (index_select: a fixed order for the gradient of parents shared by several children)
            posed.append(posed[-1].index_select(1, parent) @ local[:, level - 1])
        return torch.cat(posed, 1)[:, self._slot_order]

    def from_vertices(self, vertices) -> np.ndarray:
        """(B, V, 3) posed vertices -> (B, K, 3) keypoints by the full regressor (reference path)."""
        v = torch.as_tensor(np.asarray(vertices, np.float32))
        return torch.einsum("kv,bvd->bkd", self._regressor_weights, v).numpy()


def _skinning_transforms(body: BodyModel, body_pose, rest_bone_poses) -> torch.Tensor:
    """(B, J, 4, 4) Anny's skinning transforms of every bone for axis-angle ``body_pose`` (B, J, 3)
    (entry 0 ignored) and rest bone poses (1 or B, J, 4, 4)."""
    B, J = body_pose.shape[:2]
    pose = torch.eye(4, dtype=torch.float32).repeat(B, J, 1, 1)
    pose[:, 1:, :3, :3] = _rotvec_to_matrix(body_pose[:, 1:])
    transforms, _ = body.anny.get_bone_transforms(pose, rest_bone_poses.expand(B, -1, -1, -1))
    return transforms


def _placed(points, global_orient=None, transl=None, global_rotation=None) -> torch.Tensor:
    """(B, K, 3) body-frame points in Anny's axes -> camera frame: axes swapped, turned by
    ``global_orient`` (B, 3) axis-angle or ``global_rotation`` (B, 3, 3), moved by ``transl`` (B, 3)."""
    points = points @ _TO_CAMERA.T
    if global_orient is not None:
        global_rotation = _rotvec_to_matrix(global_orient)
    if global_rotation is not None:
        points = points @ global_rotation.transpose(-1, -2)
    if transl is not None:
        points = points + transl[:, None]
    return points


def rest_model(body: BodyModel, phenotype: torch.Tensor) -> dict:
    """Anny's rest model of each shape (S, 6) -> {"rest_vertices" (S, V, 3), "rest_bone_poses"
    (S, J, 4, 4), ...}: the per-shape part of posing."""
    model = body.anny
    S = phenotype.shape[0]
    blend = model._get_phenotype_blendshape_coefficients(
        phenotype, torch.zeros(S, len(model.local_change_labels)), torch.zeros(S, len(model.facial_action_labels)))
    return model.get_rest_model(blend)


def skin_vertices(body: BodyModel, vertex_ids, body_pose, phenotype, global_orient=None, transl=None,
                  rest: dict | None = None) -> torch.Tensor:
    """Camera-frame positions of some mesh vertices only, by linear blend skinning of those
    vertices (what a whole-mesh pass of :meth:`BodyModel.posed_vertices_torch` gives for them, up
    to float32 rounding, at a small share of its cost for a few hundred vertices).

    Parameters
    ----------
    vertex_ids : (n,) int
    body_pose : (B, J, 3) axis-angle per bone (entry 0 ignored), as :class:`BodyModel`
    phenotype : (1, 6) one shape for every row
    global_orient : (B, 3) axis-angle, camera frame; transl : (B, 3) metres
    rest : :func:`rest_model` of ``phenotype`` when already computed

    Returns
    -------
    (B, n, 3) float32 camera frame
    """
    model = body.anny
    ids = torch.as_tensor(np.asarray(vertex_ids, np.int64))
    rest = rest_model(body, phenotype) if rest is None else rest
    B, J = body_pose.shape[:2]
    transforms = _skinning_transforms(body, body_pose, rest["rest_bone_poses"])  # (B, J, 4, 4)
    # skinning weights of the chosen vertices as a dense (n, J) matrix: x_v = sum_j w_vj T_j [r_v; 1]
    weights = torch.zeros(len(ids), J, dtype=torch.float32).scatter_add_(
        1, model.vertex_bone_indices[ids].long(), model.vertex_bone_weights[ids].to(torch.float32))
    blended = (weights @ transforms[:, :, :3, :].reshape(B, J, 12)).reshape(B, len(ids), 3, 4)
    verts = rest["rest_vertices"][0, ids]  # (n, 3)
    points = (blended[..., :3] @ verts[:, :, None] + blended[..., 3:])[..., 0]  # (B, n, 3)
    return _placed(points, global_orient, transl)
