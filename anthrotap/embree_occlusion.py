"""Occlusion queries against moving people with Embree 4 called directly (ctypes), refitting the
BVH between frames instead of rebuilding it.

embreex (the binding trimesh uses) builds a new BVH for every scene and exposes no refit; the
build is over half of the cost of a 3-person frame. The same Embree library that embreex ships
is loaded here and used through its C API:

- one triangle geometry per person, sharing that person's fixed face array, with build quality
  ``RTC_BUILD_QUALITY_REFIT``: after the first build, a new frame only moves the vertices and
  refits the bounding boxes (the tree stays valid, so every query stays exact);
- people without a mesh in a frame are disabled, not removed;
- segment queries with ``rtcOccluded16`` (16-ray packets, any hit ends a ray), split over
  threads (ctypes releases the GIL during each call).

A vertex is hidden iff some triangle lies on the segment from the camera centre to it, closer
than ``dist - eps_hit`` (float32, as with embreex). Triangles are two-sided.
"""

import ctypes
import glob
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["OcclusionScene", "embree_library"]

_GEOMETRY_TRIANGLE = 0
_BUFFER_INDEX, _BUFFER_VERTEX = 0, 1
_FORMAT_UINT3, _FORMAT_FLOAT3 = 0x5003, 0x9003
_QUALITY_LOW, _QUALITY_MEDIUM, _QUALITY_REFIT = 0, 1, 3
_SCENE_DYNAMIC = 1
_PACKET = 16
_RAY_FIELDS = 12  # org xyz, tnear, dir xyz, time, tfar, mask, id, flags: 16 lanes each

_lib = None
_lib_lock = threading.Lock()


def embree_library() -> ctypes.CDLL:
    """The Embree 4 shared library shipped in the embreex wheel (loaded once)."""
    global _lib
    with _lib_lock:
        if _lib is None:
            import embreex

            libs = os.path.join(os.path.dirname(os.path.dirname(embreex.__file__)), "embreex.libs")
            found = sorted(glob.glob(os.path.join(libs, "libembree4*.so*")))
            if not found:
                raise ImportError(f"no libembree4 in {libs}")
            lib = ctypes.CDLL(found[0])
            vp, u, sz = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t
            for name, res, args in [
                ("rtcNewDevice", vp, [ctypes.c_char_p]), ("rtcReleaseDevice", None, [vp]),
                ("rtcGetDeviceError", ctypes.c_int, [vp]),
                ("rtcNewScene", vp, [vp]), ("rtcReleaseScene", None, [vp]), ("rtcCommitScene", None, [vp]),
                ("rtcSetSceneFlags", None, [vp, ctypes.c_int]), ("rtcSetSceneBuildQuality", None, [vp, ctypes.c_int]),
                ("rtcNewGeometry", vp, [vp, ctypes.c_int]), ("rtcReleaseGeometry", None, [vp]),
                ("rtcCommitGeometry", None, [vp]), ("rtcAttachGeometry", u, [vp, vp]),
                ("rtcEnableGeometry", None, [vp]), ("rtcDisableGeometry", None, [vp]),
                ("rtcSetGeometryBuildQuality", None, [vp, ctypes.c_int]),
                ("rtcSetSharedGeometryBuffer", None, [vp, ctypes.c_int, u, ctypes.c_int, vp, sz, sz, sz]),
                ("rtcUpdateGeometryBuffer", None, [vp, ctypes.c_int, u]),
                ("rtcOccluded16", None, [vp, vp, vp, vp]),
            ]:
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = res, args
            _lib = lib
    return _lib


def _aligned(shape: tuple, dtype, align: int = 64) -> np.ndarray:
    """A zeroed array whose data starts on an ``align``-byte boundary (Embree's packet layout)."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape)) * dtype.itemsize
    raw = np.zeros(n + align, np.uint8)
    start = (-raw.ctypes.data) % align
    return raw[start:start + n].view(dtype).reshape(shape)


class OcclusionScene:
    """P people sharing one face array; vertices updated per frame, BVH refitted.

    Parameters
    ----------
    faces : (F, 3) int, indices into each person's V vertices
    n_people : P
    n_vertices : V
    threads : query threads (default: CPU count)
    """

    def __init__(self, faces, n_people: int, n_vertices: int, threads: int | None = None):
        self._lib = lib = embree_library()
        self._device = lib.rtcNewDevice(None)
        if not self._device:
            raise RuntimeError("Embree: rtcNewDevice failed")
        self._scene = lib.rtcNewScene(self._device)
        lib.rtcSetSceneFlags(self._scene, _SCENE_DYNAMIC)
        lib.rtcSetSceneBuildQuality(self._scene, _QUALITY_LOW)
        self._index = np.ascontiguousarray(np.asarray(faces, np.uint32))
        self.n_people, self.n_vertices = int(n_people), int(n_vertices)
        # (V, 4) float32 per person: 16-byte stride keeps Embree's SIMD loads inside the buffer
        self._vertices = [np.zeros((self.n_vertices, 4), np.float32) for _ in range(self.n_people)]
        self._geometries, self._enabled = [], [True] * self.n_people
        for verts in self._vertices:
            geom = lib.rtcNewGeometry(self._device, _GEOMETRY_TRIANGLE)
            lib.rtcSetSharedGeometryBuffer(geom, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3, verts.ctypes.data, 0, 16,
                                           self.n_vertices)
            lib.rtcSetSharedGeometryBuffer(geom, _BUFFER_INDEX, 0, _FORMAT_UINT3, self._index.ctypes.data, 0, 12,
                                           len(self._index))
            lib.rtcSetGeometryBuildQuality(geom, _QUALITY_REFIT)
            lib.rtcCommitGeometry(geom)
            lib.rtcAttachGeometry(self._scene, geom)
            self._geometries.append(geom)
        self._threads = max(1, int(threads or os.cpu_count() or 1))
        self._pool = ThreadPoolExecutor(self._threads) if self._threads > 1 else None
        self._check("scene set-up")

    def _check(self, what: str) -> None:
        code = self._lib.rtcGetDeviceError(self._device)
        if code:
            raise RuntimeError(f"Embree error {code} during {what}")

    def update(self, vertices, present) -> None:
        """Move the people: vertices (P, V, 3) camera frame; present (P,) bool (absent: disabled)."""
        lib = self._lib
        for p, geom in enumerate(self._geometries):
            if present[p]:
                self._vertices[p][:, :3] = vertices[p]
                lib.rtcUpdateGeometryBuffer(geom, _BUFFER_VERTEX, 0)
                if not self._enabled[p]:
                    lib.rtcEnableGeometry(geom)
                lib.rtcCommitGeometry(geom)
            elif self._enabled[p]:
                lib.rtcDisableGeometry(geom)
                lib.rtcCommitGeometry(geom)
            self._enabled[p] = bool(present[p])
        lib.rtcCommitScene(self._scene)
        self._check("commit")

    def occluded(self, points, eps_hit: float) -> np.ndarray:
        """(M,) bool: a triangle lies on the segment camera centre -> point, closer than
        ``dist - eps_hit``. points (M, 3) camera frame, all in front of the camera."""
        points = np.asarray(points, np.float64)
        M = len(points)
        if M == 0 or not any(self._enabled):
            return np.zeros(M, bool)
        dist = np.linalg.norm(points, axis=1)
        n_packets = -(-M // _PACKET)
        rays = _aligned((n_packets, _RAY_FIELDS, _PACKET), np.float32)
        d = np.zeros((n_packets * _PACKET, 3), np.float64)
        d[:M] = points / dist[:, None]
        far = np.zeros(n_packets * _PACKET)
        far[:M] = np.maximum(dist - eps_hit, 0.0)
        rays[:, 4] = d[:, 0].reshape(n_packets, _PACKET)
        rays[:, 5] = d[:, 1].reshape(n_packets, _PACKET)
        rays[:, 6] = d[:, 2].reshape(n_packets, _PACKET)
        rays[:, 8] = far.reshape(n_packets, _PACKET)
        rays.view(np.uint32)[:, 9] = 0xFFFFFFFF  # ray mask: every geometry
        valid = _aligned((n_packets, _PACKET), np.int32)  # -1: lane holds a ray, 0: padding
        valid.reshape(-1)[:M] = -1
        scene, fn = self._scene, self._lib.rtcOccluded16
        stride_r, stride_v = rays.strides[0], valid.strides[0]
        base_r, base_v = rays.ctypes.data, valid.ctypes.data

        def run(lo: int, hi: int) -> None:
            for i in range(lo, hi):
                fn(base_v + i * stride_v, scene, base_r + i * stride_r, None)

        if self._pool is None or n_packets < 64:
            run(0, n_packets)
        else:
            bounds = np.linspace(0, n_packets, self._threads + 1).astype(int)
            list(self._pool.map(lambda ab: run(*ab), zip(bounds[:-1], bounds[1:])))
        # an occluded ray's tfar is set to -inf
        return (rays[:, 8].reshape(-1)[:M] == -np.inf) & (far[:M] > 0)

    def close(self) -> None:
        if self._scene:
            for geom in self._geometries:
                self._lib.rtcReleaseGeometry(geom)
            self._lib.rtcReleaseScene(self._scene)
            self._lib.rtcReleaseDevice(self._device)
            self._scene = None
        if self._pool is not None:
            self._pool.shutdown()

    def __enter__(self) -> "OcclusionScene":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
