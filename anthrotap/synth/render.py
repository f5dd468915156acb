"""Off-screen rendering of synthetic scenes with moderngl on EGL (Mesa llvmpipe: no GPU needed).

Geometry is drawn in the camera frame with the project's pinhole convention (pixel centres at
integer coordinates), so a vertex rendered at pixel (x, y) projects to exactly (x, y) with
:func:`anthrotap.camera.project`. Surfaces carry a procedural 3D noise texture evaluated in
object coordinates (the rest pose for bodies), so the texture moves with the body and optical
flow has something to track. Frames are rendered at ``supersample`` times the size and averaged
down (anti-aliasing).
"""

import functools

import cv2
import numpy as np

from .scene import SyntheticScene, transform_points

__all__ = ["render_scene", "SceneRenderer", "face_paint"]

_VERTEX_SHADER = """
#version 330
uniform vec4 K;      // fx, fy, cx, cy in pixels of the render target
uniform vec2 wh;     // render target width, height
uniform vec2 nf;     // near, far (metres)
in vec3 in_pos;      // camera frame: x right, y down, z forward
in vec3 in_tex;      // object coordinates for the texture
in vec4 in_paint;    // painted colour (rgb) and its weight (a): face and hair of the "face" style
out vec3 v_tex;
out vec4 v_paint;
out vec3 v_cam;
void main() {
    float z = in_pos.z;
    float u = K.x * in_pos.x / z + K.z;
    float v = K.y * in_pos.y / z + K.w;
    float n = nf.x, f = nf.y;
    float zndc = (f + n) / (f - n) - 2.0 * f * n / ((f - n) * z);
    gl_Position = vec4((2.0 * (u + 0.5) / wh.x - 1.0) * z, (1.0 - 2.0 * (v + 0.5) / wh.y) * z, zndc * z, z);
    v_tex = in_tex;
    v_paint = in_paint;
    v_cam = in_pos;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 tint;
uniform float freq;
uniform float contrast;  // 1: full two-colour texture (for flow); low: near-uniform skin (for detectors)
uniform float lighting;  // weight of the view-angle shading
in vec3 v_tex;
in vec4 v_paint;
in vec3 v_cam;
out vec4 f_col;
float hash(vec3 p) { p = fract(p * 0.3183099 + 0.1); p *= 17.0; return fract(p.x * p.y * p.z * (p.x + p.y + p.z)); }
float noise(vec3 x) {
    vec3 i = floor(x); vec3 f = fract(x); f = f * f * (3.0 - 2.0 * f);
    return mix(mix(mix(hash(i), hash(i + vec3(1, 0, 0)), f.x), mix(hash(i + vec3(0, 1, 0)), hash(i + vec3(1, 1, 0)), f.x), f.y),
               mix(mix(hash(i + vec3(0, 0, 1)), hash(i + vec3(1, 0, 1)), f.x), mix(hash(i + vec3(0, 1, 1)), hash(i + vec3(1, 1, 1)), f.x), f.y), f.z);
}
float fbm(vec3 x) { float v = 0.0, a = 0.5; for (int i = 0; i < 4; i++) { v += a * noise(x); x *= 2.03; a *= 0.5; } return v; }
void main() {
    vec3 nrm = normalize(cross(dFdx(v_cam), dFdy(v_cam)));
    float shade = 1.0 - lighting + lighting * abs(dot(nrm, normalize(v_cam)));
    float pattern = fbm(v_tex * freq);
    vec3 other = vec3(1.0) - tint;
    vec3 textured = mix(tint, other, smoothstep(0.35, 0.65, pattern)) * (0.55 + 0.9 * pattern);
    vec3 col = mix(tint * (0.9 + 0.2 * pattern), textured, contrast);
    col = mix(col, v_paint.rgb * (0.9 + 0.2 * pattern), clamp(v_paint.a, 0.0, 1.0));
    f_col = vec4(clamp(col * shade, 0.0, 1.0), 1.0);
}
"""

_NEAR, _FAR = 0.05, 100.0
#: Texture frequencies (features per metre) of bodies and of static scene meshes.
BODY_TEXTURE_FREQ = 28.0
SCENE_TEXTURE_FREQ = 6.0
#: Render styles: (body texture contrast, scene texture contrast, lighting weight). "texture" gives
#: optical flow strong features; "person" looks more like people (near-uniform skin tones, softer
#: background, stronger shading), so that person detectors fire on it; "face" is "person" with
#: hair, eyes, brows and a mouth painted on the head (:func:`face_paint`), so that the front of a
#: head looks unlike its back (BlazePose takes a faceless back view for a front view).
STYLES = {"texture": (1.0, 1.0, 0.25), "person": (0.12, 0.35, 0.6), "face": (0.12, 0.35, 0.6)}
SKIN_TINTS = np.array([[0.87, 0.67, 0.55], [0.55, 0.38, 0.28], [0.95, 0.78, 0.66], [0.72, 0.52, 0.40]])


def face_paint(rest_vertices: np.ndarray) -> np.ndarray:
    """(V, 4) painted colour and weight per vertex of the body model's rest mesh (Anny: metres,
    y down, the face towards -z, +x the person's left): hair over the top and back of the head,
    eyes, brows and a mouth on the front, so that the front of a head looks unlike its back."""
    v = np.asarray(rest_vertices, np.float64)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    out = np.zeros((len(v), 4), np.float32)
    head = (y < -0.565) & (np.abs(x) < 0.12)
    hair = head & ((y < -0.688) | ((z > -0.075) & (y < -0.60)))
    out[hair] = (0.16, 0.11, 0.08, 1.0)
    front = head & (z < -0.09)
    for side in (-1, 1):
        eye = front & (np.hypot(x - side * 0.031, y + 0.651) < 0.0125)
        out[eye] = (0.08, 0.07, 0.07, 1.0)
        brow = front & (np.abs(y + 0.673) < 0.005) & (np.abs(x - side * 0.031) < 0.02)
        out[brow] = (0.16, 0.11, 0.08, 1.0)
    mouth = front & (np.abs(y + 0.592) < 0.006) & (np.abs(x) < 0.021)
    out[mouth] = (0.55, 0.22, 0.22, 1.0)
    return out


@functools.lru_cache(maxsize=1)
def _context():
    import moderngl

    return moderngl.create_context(standalone=True, backend="egl")


class SceneRenderer:
    """Renders frames of one scene; GL buffers are made once and positions updated per frame."""

    def __init__(self, scene: SyntheticScene, rest_vertices: np.ndarray, supersample: int = 2, style: str = "texture"):
        import moderngl

        if style not in STYLES:
            raise ValueError(f"style: expected one of {sorted(STYLES)}, got {style!r}")
        self.style = style

        self.scene = scene
        self.ctx = ctx = _context()
        self.K = scene.intrinsics.scaled(supersample)
        W, H = self.K.width, self.K.height
        self.size = (W, H)
        self.out_size = (scene.intrinsics.width, scene.intrinsics.height)
        self.prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.prog["K"].value = (self.K.fx, self.K.fy, self.K.cx, self.K.cy)
        self.prog["wh"].value = (W, H)
        self.prog["nf"].value = (_NEAR, _FAR)
        self.fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H))],
                                   depth_attachment=ctx.depth_renderbuffer((W, H)))
        self._moderngl = moderngl
        faces = np.ascontiguousarray(scene.faces, np.int32)
        self.people = []
        paint = face_paint(rest_vertices) if style == "face" else None
        for p in range(scene.vertices.shape[0]):
            offset = np.float32(p * 7.31)  # distinct texture per person
            self.people.append(self._mesh(scene.vertices[p, 0], rest_vertices + offset, faces, paint))
        self.static = []
        for mesh in scene.occluders + ([scene.background] if scene.background is not None else []):
            self.static.append((mesh, self._mesh(mesh.vertices, mesh.vertices, mesh.faces.astype(np.int32))))

    def _mesh(self, positions, texcoords, faces, paint=None):
        pos = self.ctx.buffer(np.ascontiguousarray(positions, np.float32).tobytes(), dynamic=True)
        tex = self.ctx.buffer(np.ascontiguousarray(texcoords, np.float32).tobytes())
        if paint is None:
            paint = np.zeros((len(positions), 4), np.float32)
        col = self.ctx.buffer(np.ascontiguousarray(paint, np.float32).tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(faces, np.int32).tobytes())
        vao = self.ctx.vertex_array(self.prog, [(pos, "3f", "in_pos"), (tex, "3f", "in_tex"), (col, "4f", "in_paint")],
                                    index_buffer=ibo)
        return pos, vao

    def render(self, t: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB frame t."""
        scene = self.scene
        self.fbo.use()
        self.ctx.enable(self._moderngl.DEPTH_TEST)
        self.ctx.clear(0.2, 0.2, 0.22, 1.0)
        body_contrast, scene_contrast, lighting = STYLES[self.style]
        self.prog["lighting"].value = lighting
        self.prog["contrast"].value = scene_contrast
        self.prog["freq"].value = SCENE_TEXTURE_FREQ
        for mesh, (pos, vao) in self.static:
            pos.write(transform_points(scene.world_to_camera[t], mesh.vertices).astype(np.float32).tobytes())
            self.prog["tint"].value = tuple(float(c) for c in mesh.tint)
            vao.render()
        self.prog["freq"].value = BODY_TEXTURE_FREQ
        self.prog["contrast"].value = body_contrast
        for p, (pos, vao) in enumerate(self.people):
            pos.write(np.ascontiguousarray(scene.vertices[p, t], np.float32).tobytes())
            tint = scene.tints[p] if self.style == "texture" else SKIN_TINTS[p % len(SKIN_TINTS)]
            self.prog["tint"].value = tuple(float(c) for c in tint)
            vao.render()
        W, H = self.size
        image = np.frombuffer(self.fbo.read(components=3), np.uint8).reshape(H, W, 3)[::-1]
        if (W, H) != self.out_size:
            image = cv2.resize(image, self.out_size, interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(image)

    def release(self) -> None:
        for _, vao in self.people + [m for _, m in self.static]:
            vao.release()
        self.fbo.release()
        self.prog.release()


def render_scene(scene: SyntheticScene, rest_vertices: np.ndarray, supersample: int = 2,
                 style: str = "texture") -> np.ndarray:
    """Render every frame of ``scene``.

    Parameters
    ----------
    scene : SyntheticScene
    rest_vertices : (V, 3) float, object coordinates of the body texture (the body model's rest mesh)
    supersample : int, render at this multiple of the size and average down
    style : "texture" (strong texture for flow), "person" (skin tones, for person detectors) or
        "face" ("person" with a face and hair; ``rest_vertices`` must be Anny's rest mesh)

    Returns
    -------
    frames : (T, H, W, 3) uint8 RGB
    """
    renderer = SceneRenderer(scene, rest_vertices, supersample, style)
    try:
        return np.stack([renderer.render(t) for t in range(scene.vertices.shape[1])])
    finally:
        renderer.release()
