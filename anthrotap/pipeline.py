"""From per-person meshes over time to filtered point tracks (projection, visibility, filtering).

Works on one video: people's camera-frame vertices (P, T, V, 3) with a (P, T) mask of the frames
where each person has a mesh, one shared face array (F, 3), the intrinsics K, and the frames or
their flows. Each person contributes the same Q sampled vertices, so tracks are indexed
n = p * Q + q (N = P * Q), with ``person`` and ``vertex`` arrays giving (p, vertex id) per track.
Each stage is a plain function; :func:`annotate_meshes` chains them for library use.
"""

from typing import Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ._checks import as_array, as_array_like
from ._process import worker_threads
from .body import farthest_point_sampling
from .camera import Intrinsics, in_image, project
from .filtering import FilterParams, FilterResult, filter_tracks, training_visibility
from .flow import FlowConfig, compute_flows
from .mesh.posed_vertices import vertex_subset
from .embree_occlusion import OcclusionScene
from .visibility import DEFAULT_EPS_HIT, NEAR_Z, visible

__all__ = [
    "TrackConfig",
    "VisibilityConfig",
    "ProjectedTracks",
    "Annotation",
    "sample_track_vertices",
    "project_tracks",
    "visibility_sequence",
    "annotate_meshes",
]


class TrackConfig(BaseModel):
    """Which mesh vertices become tracks (projection stage)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    vertices_per_person: int = Field(400, ge=1, description="vertices sampled per person (farthest-point on the rest mesh)")
    seed: int = Field(0, description="chooses the first sampled vertex")


class VisibilityConfig(BaseModel):
    """Ray-casting stage settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    eps_hit: float = Field(DEFAULT_EPS_HIT, ge=0, description="hits this close (m) to the vertex do not occlude it")
    backend: Literal["embree", "torch"] = Field("embree", description="embree: BVH refitted frame to frame "
                                                "(anthrotap.embree_occlusion); torch: exact tiled Moller-Trumbore")
    device: str = Field("cpu", description="torch backend device")


class ProjectedTracks(NamedTuple):
    tracks: np.ndarray  #: (N, T, 2) float32 pixel xy, NaN where untracked or behind the camera
    tracked: np.ndarray  #: (N, T) bool, the person has a mesh in frame t
    in_view: np.ndarray  #: (N, T) bool, in front of the camera and inside the image
    person: np.ndarray  #: (N,) int64 person index p
    vertex: np.ndarray  #: (N,) int64 mesh vertex id


class Annotation(NamedTuple):
    projected: ProjectedTracks
    visible: np.ndarray  #: (N, T) bool, ray-cast visible and in view
    filtered: FilterResult
    label_visible: np.ndarray  #: (N, T) bool, usable as a visible training label


def sample_track_vertices(rest_vertices, config: TrackConfig | None = None) -> np.ndarray:
    """(Q,) int64 vertex ids spread uniformly over the rest mesh (V, 3)."""
    config = config or TrackConfig()
    rest = as_array(rest_vertices, "rest_vertices", "V,3")
    return farthest_point_sampling(rest, min(config.vertices_per_person, len(rest)), seed=config.seed)


def project_tracks(people_vertices, tracked, vertex_ids, intrinsics: Intrinsics) -> ProjectedTracks:
    """Projection stage: x[p,t,j] = Pi(v[p,t,j]) for the sampled vertices.

    Parameters
    ----------
    people_vertices : (P, T, V, 3) float, camera frame (an array or a lazily posed
        :class:`~anthrotap.mesh.posed_vertices.PosedVertices`)
    tracked : (P, T) bool
    vertex_ids : (Q,) int
    intrinsics : Intrinsics

    Returns
    -------
    ProjectedTracks with N = P * Q
    """
    dims: dict = {}
    verts = as_array_like(people_vertices, "people_vertices", "P,T,V,3", dims, dtype_kind="f")
    tracked = as_array(tracked, "tracked", "P,T", dims).astype(bool)
    ids = as_array(vertex_ids, "vertex_ids", "Q", dims).astype(np.int64)
    P, T, Q = dims["P"], dims["T"], dims["Q"]
    # only the sampled vertices are posed (a lazily posed mesh skins just those)
    xy, in_front = project(vertex_subset(verts, ids), intrinsics)
    xy = xy.transpose(0, 2, 1, 3).reshape(P * Q, T, 2)
    in_front = in_front.transpose(0, 2, 1).reshape(P * Q, T)
    tracked_n = np.repeat(tracked, Q, axis=0)
    xy[~tracked_n] = np.nan
    in_view = tracked_n & in_front & in_image(xy, intrinsics.width, intrinsics.height)
    return ProjectedTracks(xy, tracked_n, in_view, np.repeat(np.arange(P), Q), np.tile(ids, P))


def visibility_sequence(people_vertices, tracked, faces, vertex_ids, config: VisibilityConfig | None = None) -> np.ndarray:
    """Ray-casting stage over a video: in each frame, the people with a mesh occlude each other.

    Parameters
    ----------
    people_vertices : (P, T, V, 3) float
    tracked : (P, T) bool
    faces : (F, 3) int
    vertex_ids : (Q,) int
    config : VisibilityConfig, optional

    Returns
    -------
    visible : (N, T) bool with N = P * Q (False where the person has no mesh)
    """
    config = config or VisibilityConfig()
    dims: dict = {}
    verts = as_array_like(people_vertices, "people_vertices", "P,T,V,3", dims, dtype_kind="f")  # read frame by frame
    tracked = as_array(tracked, "tracked", "P,T", dims).astype(bool)
    ids = as_array(vertex_ids, "vertex_ids", "Q", dims).astype(np.int64)
    P, T, Q = dims["P"], dims["T"], dims["Q"]
    out = np.zeros((P, Q, T), bool)
    if config.backend == "embree":  # one scene for the whole video: vertices move, the BVH is refitted
        with OcclusionScene(faces, P, dims["V"], threads=worker_threads()) as scene:
            for t in range(T):
                if tracked[:, t].any():
                    out[tracked[:, t], :, t] = _visible_in_scene(scene, verts[:, t], tracked[:, t], ids,
                                                                 config.eps_hit, t)
        return out.reshape(P * Q, T)
    for t in range(T):  # one frame's scene at a time
        present = np.flatnonzero(tracked[:, t])
        if present.size == 0:
            continue
        out[present, :, t] = visible(verts[present, t], faces, eps_hit=config.eps_hit, backend=config.backend,
                                     device=config.device, query_indices=ids)
    return out.reshape(P * Q, T)


def _visible_in_scene(scene: OcclusionScene, frame_vertices, present, ids, eps_hit: float, t: int) -> np.ndarray:
    """(present people, Q) visibility of their query vertices in one frame; present: (P,) bool."""
    frame = np.asarray(frame_vertices)
    people = frame[present]
    if not np.isfinite(people).all():
        raise ValueError(f"people_vertices: frame {t} has NaN or infinite vertices of a tracked person")
    scene.update(frame, present)
    points = people[:, ids].reshape(-1, 3).astype(np.float64)
    front = points[:, 2] > NEAR_Z
    vis = np.zeros(len(points), bool)
    vis[front] = ~scene.occluded(points[front], eps_hit)
    return vis.reshape(len(people), len(ids))


def annotate_meshes(people_vertices, tracked, faces, intrinsics: Intrinsics, vertex_ids, frames=None, flows=None,
                    visibility: VisibilityConfig | None = None, flow: FlowConfig | None = None,
                    filtering: FilterParams | None = None) -> Annotation:
    """Projection, visibility, flow (from ``frames`` unless ``flows`` = (fwd, bwd) is given) and filtering.

    Shapes as in :func:`project_tracks`; frames (T, H, W, 3) uint8 RGB.
    """
    projected = project_tracks(people_vertices, tracked, vertex_ids, intrinsics)
    vis = visibility_sequence(people_vertices, tracked, faces, vertex_ids, visibility) & projected.in_view
    if flows is None:
        if frames is None:
            raise ValueError("annotate_meshes: give frames or flows")
        flows = compute_flows(frames, flow)
    result = filter_tracks(projected.tracks, projected.tracked, vis, flows[0], flows[1], filtering)
    return Annotation(projected, vis, result, training_visibility(result, projected.tracked, vis))
