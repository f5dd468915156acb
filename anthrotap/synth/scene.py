"""Synthetic multi-person scenes with exact ground truth ("Kubric for people").

A scene is 1-4 Anny people with varied phenotypes, smooth articulated motion and root paths that
cross each other, optional scene occluders (boxes, poles) that mesh recovery does not know about,
a textured background wall, and a pinhole camera that may pan and drift. World frame = the camera
frame of frame 0 (x right, y down, z forward, metres). All people share the body model's faces.

Ground truth: camera-frame vertices (P, T, V, 3) of every person. The benchmarks read tracks and
visibility from the renderer (:mod:`.referee`); :func:`ground_truth_visibility` (the project's
ray casting) is kept for comparisons with it.
"""

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from ..body import BodyModel
from ..camera import Intrinsics
from ..visibility import visible
from .motion import random_pose_sequence

__all__ = ["SceneConfig", "SyntheticScene", "Mesh", "generate_scene", "ground_truth_visibility"]


#: Range of people's walking speeds across the scene (metres per second).
WALK_SPEED_M_S = (0.2, 0.7)


class SceneConfig(BaseModel):
    """What a synthetic scene holds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_people: int = Field(2, ge=1, le=8)
    n_frames: int = Field(48, ge=2)
    fps: float = Field(30.0, gt=0)
    width: int = Field(640, ge=16)
    height: int = Field(360, ge=16)
    hfov_deg: float = Field(55.0, gt=5, lt=150)
    n_occluders: int = Field(0, ge=0, le=6, description="boxes and poles between camera and people")
    camera_motion: bool = Field(False, description="slow pan and drift of the camera")
    depth_range_m: tuple[float, float] = Field((3.5, 6.5), description="people's distance from the camera")
    motion_speed: float = Field(1.0, gt=0, description="scales the body-motion frequencies")
    leave_and_return: bool = Field(False, description="the first person walks out of view and comes back")
    start_spread: float = Field(0.3, gt=0, le=1.0, description="people start within this share of the half width "
                                "visible at their depth from the image centre (0.3: bunched, crossing mid-clip; "
                                "0.9: a line-up across the frame, like a dance group)")
    seed: int = 0


@dataclass(frozen=True)
class Mesh:
    """A static scene mesh in world coordinates with an RGB tint for rendering."""

    vertices: np.ndarray  # (V, 3) float64 world
    faces: np.ndarray  # (F, 3) int64
    tint: tuple = (0.6, 0.6, 0.6)


@dataclass
class SyntheticScene:
    """A generated scene (P people, T frames, V vertices)."""

    config: SceneConfig
    intrinsics: Intrinsics
    faces: np.ndarray  # (F, 3) int64, shared by all people
    phenotype: np.ndarray  # (P, 6) float32
    body_pose: np.ndarray  # (P, T, J, 3) float32 axis-angle
    global_orient: np.ndarray  # (P, T, 3) float32 axis-angle, camera frame
    transl: np.ndarray  # (P, T, 3) float32 camera frame
    vertices: np.ndarray  # (P, T, V, 3) float32 camera frame
    world_to_camera: np.ndarray  # (T, 4, 4) float64
    occluders: list = field(default_factory=list)  # list of Mesh (world)
    background: Mesh | None = None
    tints: np.ndarray | None = None  # (P, 3) body colours

    def occluder_triangles(self, t: int) -> np.ndarray:
        """(K, 3, 3) float64 camera-frame triangles of the scene occluders at frame t."""
        if not self.occluders:
            return np.zeros((0, 3, 3))
        tris = np.concatenate([m.vertices[m.faces] for m in self.occluders])
        return transform_points(self.world_to_camera[t], tris)


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (..., 3) points."""
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _camera_path(config: SceneConfig, rng: np.random.Generator) -> np.ndarray:
    """(T, 4, 4) world->camera transforms: identity, or a slow pan (yaw) and drift."""
    T = config.n_frames
    out = np.tile(np.eye(4), (T, 1, 1))
    if not config.camera_motion:
        return out
    sec = np.arange(T) / config.fps
    yaw = np.radians(rng.uniform(2, 5)) * np.sin(2 * np.pi * sec / rng.uniform(5, 9) + rng.uniform(0, 6.3))
    velocity = rng.uniform(-0.15, 0.15, 3) * [1.0, 0.1, 1.0]  # metres per second
    centre = velocity[None] * sec[:, None]
    for t in range(T):
        R = Rotation.from_euler("y", yaw[t]).as_matrix().T  # camera turns by yaw: world->camera is its inverse
        out[t, :3, :3] = R
        out[t, :3, 3] = -R @ centre[t]
    return out


def _occluders(config: SceneConfig, rng: np.random.Generator, ground_y: float) -> list:
    import trimesh

    meshes = []
    tan = np.tan(np.radians(config.hfov_deg) / 2)
    for k in range(config.n_occluders):
        depth = rng.uniform(1.8, 2.8)
        x = rng.uniform(-0.6, 0.6) * depth * tan
        if k % 2 == 0:  # pole from the ground up out of view
            radius, height = rng.uniform(0.06, 0.14), 4.0
            mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=24)
            mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            mesh.apply_translation([x, ground_y - height / 2, depth])
        else:  # box standing on the ground
            size = rng.uniform([0.3, 0.5, 0.3], [0.7, 1.3, 0.6])
            mesh = trimesh.creation.box(extents=size)
            mesh = mesh.subdivide().subdivide()
            mesh.apply_translation([x, ground_y - size[1] / 2, depth])
        tint = tuple(rng.uniform(0.3, 0.9, 3))
        meshes.append(Mesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), tint))
    return meshes


def _background(depth: float = 14.0) -> Mesh:
    """A wall facing the camera, split in a grid so the texture coordinates interpolate well."""
    n, half_w, half_h = 8, 16.0 * depth / 14.0, 10.0 * depth / 14.0
    xs, ys = np.meshgrid(np.linspace(-half_w, half_w, n + 1), np.linspace(-half_h, half_h, n + 1))
    verts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, depth)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return Mesh(verts, faces, (0.55, 0.5, 0.45))


def generate_scene(config: SceneConfig, body: BodyModel) -> SyntheticScene:
    """Generate people, motion, occluders and camera for ``config`` (deterministic in its seed)."""
    rng = np.random.default_rng(config.seed)
    P, T = config.n_people, config.n_frames
    K = Intrinsics.from_fov(config.width, config.height, config.hfov_deg)
    tan = np.tan(np.radians(config.hfov_deg) / 2)
    ground_y = 1.1  # camera 1.1 m above the ground

    phenotype = rng.uniform(0.15, 0.85, (P, 6)).astype(np.float32)
    phenotype[:, 1] = rng.uniform(0.45, 0.8, P)  # adults
    rest = body.posed_vertices(np.zeros((P, body.n_bones, 3), np.float32), phenotype=phenotype)
    feet = rest[:, :, 1].max(axis=1)  # lowest point below the root (y down)

    world_to_camera = _camera_path(config, rng)
    sec = np.arange(T) / config.fps
    duration = T / config.fps
    depths = np.sort(rng.uniform(*config.depth_range_m, P))
    rng.shuffle(depths)
    body_pose = np.empty((P, T, body.n_bones, 3), np.float32)
    go = np.empty((P, T, 3), np.float32)
    tr = np.empty((P, T, 3), np.float32)

    def wave(amplitude, freq_hz):
        return amplitude * np.sin(2 * np.pi * rng.uniform(*freq_hz) * sec + rng.uniform(0, 2 * np.pi))

    for p in range(P):
        body_pose[p] = random_pose_sequence(body.bone_labels, T, config.fps, rng, config.motion_speed)
        half = 0.55 * depths[p] * tan  # half the visible width at this depth
        direction = 1.0 if p % 2 == 0 else -1.0  # alternate directions: paths cross mid-clip
        speed = direction * rng.uniform(*WALK_SPEED_M_S)
        x = np.clip(rng.uniform(-config.start_spread, config.start_spread) * half + speed * (sec - duration / 2), -half, half)
        if config.leave_and_return and p == 0:  # out past the left edge and back, once per clip
            x = half * (0.3 - 2.6 * np.sin(np.pi * sec / duration) ** 2)
        z = depths[p] + wave(0.3, (0.1, 0.3))
        y = ground_y - feet[p] + wave(0.03, (1.0, 2.0))
        yaw0 = rng.uniform(-0.8, 0.8) + (np.pi if rng.uniform() < 0.25 else 0.0)  # some face away
        yaw = yaw0 + wave(rng.uniform(0.4, 1.2), (0.1, 0.4))
        tilt = wave(0.08, (0.2, 0.6))
        for t in range(T):
            R_body = Rotation.from_euler("yx", [yaw[t], tilt[t]])
            R_cam = Rotation.from_matrix(world_to_camera[t, :3, :3])
            go[p, t] = (R_cam * R_body).as_rotvec()
            tr[p, t] = transform_points(world_to_camera[t], np.array([x[t], y[t], z[t]]))
    verts = np.empty((P, T, body.n_vertices, 3), np.float32)
    for p in range(P):
        verts[p] = body.posed_vertices(body_pose[p], phenotype[p:p + 1], go[p], tr[p])
    tints = rng.uniform(0.35, 0.95, (P, 3)).astype(np.float32)
    return SyntheticScene(config, K, body.faces, phenotype, body_pose, go, tr, verts, world_to_camera,
                          _occluders(config, rng, ground_y), _background(max(14.0, config.depth_range_m[1] + 6.0)), tints)


def ground_truth_visibility(scene: SyntheticScene, query_indices=None, with_occluders: bool = True) -> np.ndarray:
    """Exact visibility of the people's vertices, including occlusion by scene objects.

    Parameters
    ----------
    scene : SyntheticScene
    query_indices : (Q,) int, optional, vertices to test (default all V)
    with_occluders : bool, count the scene occluders as blockers

    Returns
    -------
    visible : (P, T, Q) bool (ray casting only; image bounds are not applied)
    """
    P, T = scene.vertices.shape[:2]
    out = []
    for t in range(T):
        extra = scene.occluder_triangles(t) if with_occluders and scene.occluders else None
        out.append(visible(scene.vertices[:, t], scene.faces, extra_triangles=extra, query_indices=query_indices))
    return np.stack(out, axis=1)
