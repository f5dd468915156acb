"""Visibility of mesh vertices by ray casting (Sec. 3 of the AnthroTAP paper).

Works on one frame: vertices (P, V, 3) of P people in the camera frame (metres, camera centre at
the origin) sharing one triangle array (F, 3). A vertex is visible iff the segment from the camera
centre to it hits no triangle of any person (and no extra scene triangle, when given) closer than
``dist - eps_hit``. Triangles are two-sided. Vertices at or behind the camera plane are not
visible. Image bounds play no part here (the projection stage handles them).

Backends
--------
``"embree"`` (default)
    embreex (the Embree binding trimesh uses): one BVH over the frame's indexed triangle mesh,
    first hit per unit ray (float32; agrees with the exact float64 torch backend on >= 99.99%).
    Over a video, :func:`anthrotap.pipeline.visibility_sequence` keeps one Embree scene and
    refits its BVH frame to frame instead (:mod:`anthrotap.embree_occlusion`, same float32 test).
``"torch"``
    Exact Moller-Trumbore in torch on CPU or GPU. All rays share the camera centre, so a ray
    through image-plane point (x/z, y/z) can only hit triangles whose image-plane bounding box
    contains that point: rays and triangles are binned into ``tiles x tiles`` image-plane tiles
    and each tile tests its rays against its triangles only (``tiles=1`` is the naive all-pairs
    test of the paper, chunked to bound memory). Triangles that reach behind the camera plane
    are tested against every ray.
"""

from typing import Literal

import numpy as np

from ._checks import as_array

__all__ = ["visible", "DEFAULT_EPS_HIT", "NEAR_Z"]

#: Default tolerance (metres): hits closer than this to the target vertex do not occlude it.
DEFAULT_EPS_HIT = 1e-4
#: Vertices and triangle corners with z at or below this (metres) count as behind the camera.
NEAR_Z = 1e-6
#: Largest ray x triangle block evaluated at once by the torch backend.
_MAX_PAIRS_PER_BLOCK = 1 << 22


def visible(
    vertices,
    faces,
    eps_hit: float = DEFAULT_EPS_HIT,
    backend: Literal["embree", "torch"] = "embree",
    extra_triangles=None,
    device: str = "cpu",
    tiles: int = 32,
    dtype: str = "float64",
    query_indices=None,
) -> np.ndarray:
    """Ray-cast visibility of every vertex of every person in one frame.

    Parameters
    ----------
    vertices : (P, V, 3) float
        Camera-frame vertices of P people (metres).
    faces : (F, 3) int
        Triangles indexing the V vertices of one person (shared by all people).
    eps_hit : float
        Hits within this distance (metres) of the vertex do not occlude it.
    backend : {"embree", "torch"}
    extra_triangles : (K, 3, 3) float, optional
        Scene geometry that blocks rays but whose visibility is not asked (e.g. ground-truth
        occluders in synthetic scenes).
    device, tiles, dtype
        Torch backend only: device, image-plane tiles per side, and "float64" or "float32".
    query_indices : (Q,) int, optional
        Only test these vertices of each person (occlusion still uses every triangle).

    Returns
    -------
    visible : (P, V) bool, or (P, Q) bool with ``query_indices``
    """
    dims: dict = {}
    verts = as_array(vertices, "vertices", "P,V,3", dims, dtype=np.float64)
    faces = as_array(faces, "faces", "F,3", dims)
    if not np.issubdtype(faces.dtype, np.integer):
        raise TypeError(f"faces: expected an integer array, got {faces.dtype}")
    P, V = dims["P"], dims["V"]
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        raise ValueError(f"faces: indices must lie in [0, {V}), got [{faces.min()}, {faces.max()}]")
    if not np.isfinite(verts).all():
        raise ValueError("vertices: contain NaN or infinite values")
    if eps_hit < 0:
        raise ValueError(f"eps_hit: expected >= 0, got {eps_hit}")
    verts_all = verts
    triangles = verts[:, faces].reshape(-1, 3, 3)  # (P*F, 3, 3)
    if extra_triangles is not None:
        extra = as_array(extra_triangles, "extra_triangles", "K,3,3", dtype=np.float64)
        triangles = np.concatenate([triangles, extra])
    if query_indices is not None:
        query_indices = as_array(query_indices, "query_indices", "Q")
        if query_indices.size and (query_indices.min() < 0 or query_indices.max() >= V):
            raise ValueError(f"query_indices: expected values in [0, {V})")
        verts = verts[:, query_indices]
    points = verts.reshape(P * verts.shape[1], 3)
    if backend == "embree":
        stacked = verts_all.reshape(-1, 3)
        index = (faces[None] + (np.arange(P) * V)[:, None, None]).reshape(-1, 3)
        if extra_triangles is not None:  # appended as their own vertices
            index = np.concatenate([index, len(stacked) + np.arange(3 * len(extra)).reshape(-1, 3)])
            stacked = np.concatenate([stacked, extra.reshape(-1, 3)])
        blocked = _blocked_embree(points, stacked, index, eps_hit)
    elif backend == "torch":
        blocked = _blocked_torch(points, triangles, eps_hit, device=device, tiles=tiles, dtype=dtype)
    else:
        raise ValueError(f"backend: expected 'embree' or 'torch', got {backend!r}")
    in_front = points[:, 2] > NEAR_Z
    return (in_front & ~blocked).reshape(P, -1)


def _blocked_embree(points: np.ndarray, vertices: np.ndarray, index: np.ndarray, eps_hit: float) -> np.ndarray:
    """(M,) bool: a triangle lies on the segment origin -> point, closer than dist - eps_hit.

    One embree BVH over the frame's indexed triangle mesh (vertices (Vt,3), index (K,3)); the
    first hit along each unit ray is compared with the point's distance.
    """
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    M = len(points)
    blocked = np.zeros(M, bool)
    query = np.flatnonzero(points[:, 2] > NEAR_Z)
    if query.size == 0 or len(index) == 0:
        return blocked
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(index, np.int32))
    dist = np.linalg.norm(points[query], axis=1)
    dirs = np.ascontiguousarray(points[query] / dist[:, None], np.float32)
    hits = scene.run(np.zeros_like(dirs), dirs, output=1)
    hit_dist = np.where(hits["geomID"] != -1, hits["tfar"].astype(np.float64), np.inf)
    blocked[query] = hit_dist < dist - eps_hit
    return blocked


def _tile_of(ab: np.ndarray, lo: np.ndarray, size: np.ndarray, tiles: int) -> np.ndarray:
    """(..., 2) image-plane coordinates -> (..., 2) int tile indices, clipped to the grid."""
    return np.clip(np.floor((ab - lo) / size).astype(np.int64), 0, tiles - 1)


def _blocked_torch(points, triangles, eps_hit, device="cpu", tiles=32, dtype="float64") -> np.ndarray:
    """Tiled exact Moller-Trumbore; see the module docstring."""
    import torch

    tdtype = {"float64": torch.float64, "float32": torch.float32}[dtype]
    M = len(points)
    blocked = np.zeros(M, bool)
    query = np.flatnonzero(points[:, 2] > NEAR_Z)
    if query.size == 0 or len(triangles) == 0:
        return blocked
    q = points[query]
    ray_ab = q[:, :2] / q[:, 2:3]
    tiles = max(1, int(tiles))
    lo = ray_ab.min(axis=0)
    size = np.maximum((ray_ab.max(axis=0) - lo) / tiles, 1e-12)

    front = (triangles[:, :, 2] > NEAR_Z).all(axis=1)
    tri_front = np.flatnonzero(front)
    tri_any = np.flatnonzero(~front)  # reach behind the camera: test against every ray
    tri_ab = triangles[tri_front, :, :2] / triangles[tri_front, :, 2:3]
    t_lo = _tile_of(tri_ab.min(axis=1), lo, size, tiles)
    t_hi = _tile_of(tri_ab.max(axis=1), lo, size, tiles)
    # drop triangles entirely outside the rays' bounding box
    outside = ((tri_ab.max(axis=1) < lo) | (tri_ab.min(axis=1) > lo + size * tiles)).any(axis=1)
    keep = ~outside
    tri_front, t_lo, t_hi = tri_front[keep], t_lo[keep], t_hi[keep]
    span = t_hi - t_lo + 1
    counts = span[:, 0] * span[:, 1]
    tri_rep = np.repeat(np.arange(len(tri_front)), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    tile_x = t_lo[tri_rep, 0] + offset % span[tri_rep, 0]
    tile_y = t_lo[tri_rep, 1] + offset // span[tri_rep, 0]
    tri_tile = tile_y * tiles + tile_x
    order = np.argsort(tri_tile, kind="stable")
    tri_tile, tri_ids = tri_tile[order], tri_front[tri_rep[order]]

    r_tile = _tile_of(ray_ab, lo, size, tiles)
    ray_tile = r_tile[:, 1] * tiles + r_tile[:, 0]
    ray_order = np.argsort(ray_tile, kind="stable")
    ray_tile_sorted = ray_tile[ray_order]

    dev = torch.device(device)
    tri = torch.as_tensor(triangles, dtype=tdtype, device=dev)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    tvec = -v0  # ray origin (0) minus v0
    # per triangle: det = d.(e2 x e1), u*det = d.(e2 x tvec), v*det = d.(tvec x e1), s*det = e2.(tvec x e1)
    coeffs = torch.stack([torch.cross(e2, e1, dim=1), torch.cross(e2, tvec, dim=1), torch.cross(tvec, e1, dim=1)], 1)
    s_num = (e2 * coeffs[:, 2]).sum(1)
    dirs = torch.as_tensor(q, dtype=tdtype, device=dev)  # unnormalised: hit point = s * q
    s_max = torch.as_tensor(1.0 - eps_hit / np.linalg.norm(q, axis=1), dtype=tdtype, device=dev)
    out = torch.zeros(len(q), dtype=torch.bool, device=dev)

    def test(ray_idx: np.ndarray, tri_idx: np.ndarray):
        if ray_idx.size == 0 or tri_idx.size == 0:
            return
        tri_t = torch.as_tensor(tri_idx, device=dev)
        C = coeffs[tri_t].permute(2, 1, 0).reshape(3, 3 * len(tri_idx))  # (xyz, 3C) as [k, c]
        sn = s_num[tri_t]
        step = max(1, _MAX_PAIRS_PER_BLOCK // len(tri_idx))
        for start in range(0, ray_idx.size, step):
            r = torch.as_tensor(ray_idx[start:start + step], device=dev)
            prod = (dirs[r] @ C).reshape(len(r), 3, len(tri_idx))  # (R, 3, C): det, u*det, v*det
            det = prod[:, 0]
            sign = torch.sign(det)
            adet = det.abs()
            u = prod[:, 1] * sign
            v = prod[:, 2] * sign
            s = sn[None] * sign
            hit = (adet > 0) & (u >= 0) & (v >= 0) & (u + v <= adet) & (s > 0) & (s < s_max[r][:, None] * adet)
            out[r] |= hit.any(dim=1)

    tile_ids, t_start = np.unique(tri_tile, return_index=True)
    t_end = np.append(t_start[1:], len(tri_tile))
    r_start = np.searchsorted(ray_tile_sorted, tile_ids, side="left")
    r_end = np.searchsorted(ray_tile_sorted, tile_ids, side="right")
    for a0, a1, b0, b1 in zip(t_start, t_end, r_start, r_end):  # one tile at a time
        test(ray_order[b0:b1], tri_ids[a0:a1])
    test(np.arange(len(q)), tri_any)
    blocked[query] = out.cpu().numpy()
    return blocked
