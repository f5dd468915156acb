"""Mesh vertices of person tracks posed on demand, a window of frames at a time.

A video's meshes as one array (P, T, V, 3) grow with its length (3 people x 1,000 frames of the
13,718-vertex Anny mesh: 494 MB in float32). Stages read them frame by frame (ray casting) or
in windows (projection, overlays), so :class:`PosedVertices` keeps only the pose parameters and
poses the frames asked for, caching the last window. :meth:`PosedVertices.subset` poses only
some vertices (projection of the sampled track vertices, overlays): for Anny by linear blend
skinning of those vertices alone (:func:`anthrotap.mesh.keypoints.skin_vertices`), the same
numbers as posing the whole mesh up to float32 rounding.
"""

import numpy as np

__all__ = ["PosedVertices", "vertex_windows", "vertex_subset"]


class PosedVertices:
    """(P, T, V, 3) float32 camera-frame vertices, NaN where not tracked, posed on access.

    Parameters
    ----------
    model : a body model with ``n_vertices`` and ``posed_vertices(body_pose (n, J, 3), shape (1, S),
        global_orient (n, 3), transl (n, 3)) -> (n, V, 3)`` (Anny or SMPL)
    body_pose : (P, T, J, 3); shape : (P, S); global_orient, transl : (P, T, 3)
    tracked : (P, T) bool
    window : frames posed together (and cached)

    ``x[:, t0:t1]`` and ``x.window(t0, t1)`` give (P, t1 - t0, V, 3); ``x[p, t]``, ``x[:, t]`` and
    ``x[people, t]`` one frame; ``np.asarray(x)`` the whole sequence.
    """

    dtype = np.dtype(np.float32)
    ndim = 4

    def __init__(self, model, body_pose, shape, global_orient, transl, tracked, window: int = 32):
        self.model = model
        self.body_pose, self.shape_params = np.asarray(body_pose), np.asarray(shape)
        self.global_orient, self.transl = np.asarray(global_orient), np.asarray(transl)
        self.tracked = np.asarray(tracked, bool)
        P, T = self.tracked.shape
        self.shape = (P, T, int(model.n_vertices), 3)
        self.window_frames = max(1, int(window))
        self._cached: tuple[int, int, np.ndarray] | None = None

    def __len__(self) -> int:
        return self.shape[0]

    def window(self, t0: int, t1: int) -> np.ndarray:
        """(P, t1 - t0, V, 3) vertices of frames t0 <= t < t1."""
        T = self.shape[1]
        t0, t1 = max(0, int(t0)), min(T, int(t1))
        if self._cached and self._cached[0] <= t0 and t1 <= self._cached[1]:
            c0, _, block = self._cached
            return block[:, t0 - c0:t1 - c0]
        P, V = self.shape[0], self.shape[2]
        out = np.full((P, max(t1 - t0, 0), V, 3), np.nan, np.float32)
        for p in range(P):
            ts = t0 + np.flatnonzero(self.tracked[p, t0:t1])
            if len(ts):
                out[p, ts - t0] = self.model.posed_vertices(self.body_pose[p, ts], self.shape_params[p:p + 1],
                                                            self.global_orient[p, ts], self.transl[p, ts])
        self._cached = (t0, t1, out)
        return out

    def subset(self, vertex_ids, batch: int = 512) -> np.ndarray:
        """(P, T, n, 3) float32 camera-frame positions of vertices ``vertex_ids`` (n,), NaN where
        not tracked. For Anny only those vertices are skinned (a few per cent of a whole-mesh
        pass for a few hundred vertices); other models pose whole windows and index them."""
        from ..body import BodyModel

        ids = np.asarray(vertex_ids, np.int64)
        if not isinstance(self.model, BodyModel):
            return _indexed(self, ids)
        import torch

        from .keypoints import rest_model, skin_vertices

        P, T = self.shape[:2]
        out = np.full((P, T, len(ids), 3), np.nan, np.float32)
        with torch.no_grad():
            for p in range(P):
                rows = np.flatnonzero(self.tracked[p])
                if not len(rows):
                    continue
                shape = torch.as_tensor(self.shape_params[p:p + 1], dtype=torch.float32)
                rest = rest_model(self.model, shape)
                for start in range(0, len(rows), batch):
                    ts = rows[start:start + batch]
                    part = lambda a: torch.from_numpy(np.ascontiguousarray(a[p, ts], np.float32))
                    out[p, ts] = skin_vertices(self.model, ids, part(self.body_pose), shape, part(self.global_orient),
                                               part(self.transl), rest).numpy()
        return out

    def frame(self, t: int) -> np.ndarray:
        """(P, V, 3) vertices of frame t (posing the window that holds it)."""
        t = int(t)
        if not (self._cached and self._cached[0] <= t < self._cached[1]):
            start = (t // self.window_frames) * self.window_frames
            self.window(start, start + self.window_frames)
        return self.window(t, t + 1)[:, 0]

    def windows(self):
        """Yield (t0, t1, (P, t1 - t0, V, 3)) over the whole sequence."""
        for t0 in range(0, self.shape[1], self.window_frames):
            t1 = min(t0 + self.window_frames, self.shape[1])
            yield t0, t1, self.window(t0, t1)

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        people, time, rest = key[0], (key[1] if len(key) > 1 else slice(None)), key[2:]
        if isinstance(time, (int, np.integer)):
            return self.frame(time)[(people,) + rest]
        if isinstance(time, slice) and time.step in (None, 1):
            t0, t1, _ = time.indices(self.shape[1])
            return self.window(t0, t1)[(people, slice(None)) + rest]
        return np.asarray(self)[key]

    def __array__(self, dtype=None, copy=None):
        whole = self.window(0, self.shape[1])
        return whole if dtype is None else whole.astype(dtype)


def vertex_windows(vertices, frames: int = 32):
    """Yield (t0, t1, (P, t1 - t0, V, 3)) blocks of a (P, T, V, 3) vertex array or
    :class:`PosedVertices` (its own window size), covering all T frames in order."""
    if isinstance(vertices, PosedVertices):
        yield from vertices.windows()
        return
    T = vertices.shape[1]
    for t0 in range(0, T, frames):
        yield t0, min(t0 + frames, T), vertices[:, t0:t0 + frames]


def vertex_subset(vertices, vertex_ids) -> np.ndarray:
    """(P, T, n, 3) float32 the vertices ``vertex_ids`` (n,) of a (P, T, V, 3) vertex array or
    :class:`PosedVertices` (which skins only those vertices, :meth:`PosedVertices.subset`)."""
    if isinstance(vertices, PosedVertices):
        return vertices.subset(vertex_ids)
    return _indexed(vertices, np.asarray(vertex_ids, np.int64))


def _indexed(vertices, ids: np.ndarray) -> np.ndarray:
    """(P, T, n, 3) float32 ``vertices[:, :, ids]``, a window at a time (a cache array stays on
    disk; a :class:`PosedVertices` poses whole windows, NaN where not tracked)."""
    P, T = vertices.shape[:2]
    out = np.empty((P, T, len(ids), 3), np.float32)
    for t0, t1, block in vertex_windows(vertices):
        out[:, t0:t1] = block[:, :, ids]
    return out
