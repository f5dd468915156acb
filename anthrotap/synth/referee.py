"""Ground truth of a synthetic scene from the renderer, independent of the code under test.

The benchmarks judge projection and visibility, so their truth must not come from
:func:`anthrotap.camera.project` or :func:`anthrotap.visibility.visible`. Here the rasteriser
decides: every person's faces are drawn with OpenGL (moderngl on EGL, the same pinhole shader
as the frames) into a float buffer holding, per pixel, the camera depth of the nearest surface
and the id of the face that won the depth test (``gl_PrimitiveID``). A vertex is visible when,
at the pixel it projects to, either one of its own faces won, or the nearest surface there is
not in front of it by more than ``tol_px`` pixels' width at its depth (a vertex on its own silhouette, where the pixel
centre falls just outside its faces). 2D positions are the pinhole formula written out here.

Rendered at ``supersample`` times the frame size; the pixel is the one containing the vertex.
Agreement with exact ray casting (``tests/synth/test_scene_render.py``, /tmp-free: measured by
``bench/label_quality.py --referee``) is 98-99% of in-view vertices at 640x360: the two differ on
silhouette and sub-pixel geometry (fingers, ears), where visibility is ill-defined anyway.
"""

import functools

import numpy as np

from .render import _NEAR, _FAR, _context
from .scene import SyntheticScene, transform_points

__all__ = ["RenderedTruth", "rendered_truth", "pinhole"]

_VERTEX = """
#version 330
uniform vec4 K;      // fx, fy, cx, cy in pixels of the target (centres at integers)
uniform vec2 wh;     // target width, height
uniform vec2 nf;     // near, far
in vec3 in_pos;      // camera frame: x right, y down, z forward
out vec3 v_cam;
void main() {
    float z = in_pos.z;
    vec2 px = vec2(K.x * in_pos.x / z + K.z, K.y * in_pos.y / z + K.w);
    float zndc = (nf.y + nf.x) / (nf.y - nf.x) - 2.0 * nf.y * nf.x / ((nf.y - nf.x) * z);
    gl_Position = vec4((2.0 * (px.x + 0.5) / wh.x - 1.0) * z, (1.0 - 2.0 * (px.y + 0.5) / wh.y) * z, zndc * z, z);
    v_cam = in_pos;
}
"""
_ID_SHADER = """
#version 330
uniform float base;  // id of this mesh's first face
in vec3 v_cam;
out vec2 f_out;      // depth (metres along z), face id + 1 (0: background)
void main() { f_out = vec2(v_cam.z, base + float(gl_PrimitiveID) + 1.0); }
"""


def pinhole(points: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) float64 pixel xy (centres at integers); NaN at z <= 0."""
    p = np.asarray(points, np.float64)
    z = np.where(p[..., 2] > 0, p[..., 2], np.nan)
    return np.stack([fx * p[..., 0] / z + cx, fy * p[..., 1] / z + cy], -1)


class RenderedTruth:
    """True tracks (N, T, 2) float64, visibility (N, T) bool and in-view mask (N, T) bool,
    track n = p * Q + q as in :mod:`anthrotap.pipeline`."""

    def __init__(self, tracks, visible, in_view):
        self.tracks, self.visible, self.in_view = tracks, visible, in_view


@functools.lru_cache(maxsize=4)
def _vertex_faces(faces_bytes: bytes, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of the faces around each vertex: (offsets (V+1,), face ids)."""
    faces = np.frombuffer(faces_bytes, np.int64).reshape(-1, 3)
    v = faces.ravel()
    f = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(v, kind="stable")
    counts = np.bincount(v, minlength=n_vertices)
    return np.concatenate([[0], np.cumsum(counts)]), f[order]


def rendered_truth(scene: SyntheticScene, query_indices, supersample: int = 8, tol_px: float = 2.0,
                   with_occluders: bool = True) -> RenderedTruth:
    """Render the scene's depth and face ids and read the truth of vertices ``query_indices``.

    Parameters
    ----------
    scene : SyntheticScene (P people, T frames)
    query_indices : (Q,) int vertex ids sampled on every person
    supersample : render at this multiple of the frame size
    tol_px : depth tolerance of the silhouette case, in render pixels' width at the vertex's depth
    with_occluders : draw the scene occluders (else people alone)
    """
    import moderngl

    ids = np.asarray(query_indices, np.int64)
    P, T, V = scene.vertices.shape[:3]
    Q = len(ids)
    K = scene.intrinsics
    Ks = K.scaled(supersample)
    W, H = Ks.width, Ks.height
    faces = np.ascontiguousarray(scene.faces, np.int64)
    F = len(faces)
    offsets, around = _vertex_faces(faces.tobytes(), V)
    ctx = _context()
    prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_ID_SHADER)
    prog["K"].value = (Ks.fx, Ks.fy, Ks.cx, Ks.cy)
    prog["wh"].value = (W, H)
    prog["nf"].value = (_NEAR, _FAR)
    fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), components=2, dtype="f4")],
                          depth_attachment=ctx.depth_renderbuffer((W, H)))
    meshes = []  # (buffer, vao, positions per frame or None for bodies, face id base)

    def add(positions, tri, base):
        pos = ctx.buffer(np.ascontiguousarray(positions, np.float32).tobytes(), dynamic=True)
        ibo = ctx.buffer(np.ascontiguousarray(tri, np.int32).tobytes())
        vao = ctx.vertex_array(prog, [(pos, "3f", "in_pos")], index_buffer=ibo)
        meshes.append((pos, vao, ibo, base))

    for p in range(P):
        add(scene.vertices[p, 0], faces, p * F)
    statics = scene.occluders if with_occluders else []
    for k, mesh in enumerate(statics):
        add(mesh.vertices, mesh.faces, P * F + k * 1_000_000)  # ids past every body face
    tracks = pinhole(scene.vertices[:, :, ids], K.fx, K.fy, K.cx, K.cy)  # (P, T, Q, 2)
    visible = np.zeros((P, T, Q), bool)
    try:
        for t in range(T):
            fbo.use()
            ctx.enable(moderngl.DEPTH_TEST)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            for p in range(P):
                meshes[p][0].write(np.ascontiguousarray(scene.vertices[p, t], np.float32).tobytes())
            for k, mesh in enumerate(statics):
                meshes[P + k][0].write(transform_points(scene.world_to_camera[t], mesh.vertices).astype(np.float32).tobytes())
            for pos, vao, _, base in meshes:
                prog["base"].value = float(base)
                vao.render()
            buf = np.frombuffer(fbo.read(components=2, dtype="f4"), np.float32).reshape(H, W, 2)[::-1]
            depth, face = buf[..., 0], buf[..., 1].round().astype(np.int64) - 1  # -1: background
            for p in range(P):
                xy = pinhole(scene.vertices[p, t, ids], Ks.fx, Ks.fy, Ks.cx, Ks.cy)
                ix, iy = np.round(xy[:, 0]), np.round(xy[:, 1])
                inside = np.isfinite(ix) & (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
                ix = np.where(inside, ix, 0).astype(np.int64)
                iy = np.where(inside, iy, 0).astype(np.int64)
                z = scene.vertices[p, t, ids, 2].astype(np.float64)
                won = face[iy, ix]
                own = np.zeros(Q, bool)
                for q in np.flatnonzero(inside & (won >= p * F) & (won < (p + 1) * F)):
                    v = ids[q]
                    own[q] = (won[q] - p * F) in around[offsets[v]:offsets[v + 1]]
                nearest = np.where(won >= 0, depth[iy, ix], np.inf)
                visible[p, t] = inside & (own | (nearest >= z - tol_px * z / Ks.fx))
    finally:
        for pos, vao, ibo, _ in meshes:
            vao.release(); pos.release(); ibo.release()
        fbo.release()
        prog.release()
    in_view = (np.isfinite(tracks).all(-1) & (tracks[..., 0] >= -0.5) & (tracks[..., 0] < K.width - 0.5)
               & (tracks[..., 1] >= -0.5) & (tracks[..., 1] < K.height - 0.5))
    per_track = lambda a: np.moveaxis(a, 2, 1).reshape(P * Q, T, *a.shape[3:])
    return RenderedTruth(per_track(tracks), per_track(visible) & per_track(in_view), per_track(in_view))
