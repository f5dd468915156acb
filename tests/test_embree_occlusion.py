"""The refitted Embree scene used over videos agrees with exact ray casting frame after frame,
also when people leave and come back."""

import numpy as np
import pytest

from anthrotap.embree_occlusion import OcclusionScene
from anthrotap.pipeline import VisibilityConfig, visibility_sequence
from anthrotap.visibility import visible

TRI = np.array([[0, 1, 2]])


def _blocker(z, half=1.0):
    return np.array([[-half, -half, z], [3 * half, -half, z], [-half, 3 * half, z]], float)


def test_moving_blocker_refit_and_disabled_people():
    with OcclusionScene(TRI, n_people=2, n_vertices=3, threads=2) as scene:
        target = np.array([[0.0, 0.0, 4.0], [0.05, 0.0, 4.0], [0.0, 0.05, 4.0]])
        for shift, hidden in ((0.0, True), (10.0, False), (0.0, True)):  # the blocker moves away and back
            scene.update(np.stack([_blocker(2.0) + [shift, 0, 0], target]), np.array([True, True]))
            assert scene.occluded(target, 1e-4).all() == hidden
        scene.update(np.stack([_blocker(2.0), target]), np.array([False, True]))  # blocker absent
        assert not scene.occluded(target, 1e-4).any()
        scene.update(np.stack([_blocker(2.0), target]), np.array([True, True]))  # and back
        assert scene.occluded(target, 1e-4).all()
        assert not scene.occluded(target, 3.0).any()  # eps_hit larger than the gap


def test_video_visibility_agrees_with_exact_ray_casting(body):
    from anthrotap.synth import SceneConfig, generate_scene

    scene = generate_scene(SceneConfig(n_people=3, n_frames=12, seed=31), body)
    tracked = np.ones(scene.vertices.shape[:2], bool)
    tracked[1, 3:6] = False  # a person leaves and returns
    tracked[:, 8] = False  # nobody
    ids = np.arange(0, scene.vertices.shape[2], 7)
    refit = visibility_sequence(scene.vertices, tracked, scene.faces, ids, VisibilityConfig())
    P, Q = len(tracked), len(ids)
    refit = refit.reshape(P, Q, -1)
    for t in range(tracked.shape[1]):
        present = np.flatnonzero(tracked[:, t])
        assert not refit[~tracked[:, t], :, t].any()
        if present.size == 0:
            continue
        exact = visible(scene.vertices[present, t], scene.faces, backend="torch", query_indices=ids)
        assert (refit[present, :, t] == exact).mean() >= 0.999, t


def test_nan_vertices_of_a_tracked_person_are_an_error(body):
    verts = np.repeat(body.rest_vertices[None, None] + [0, 0, 4.0], 2, axis=1).astype(np.float32)
    verts[0, 1, 5] = np.nan
    with pytest.raises(ValueError, match="frame 1"):
        visibility_sequence(verts, np.ones((1, 2), bool), body.faces, np.arange(10))
