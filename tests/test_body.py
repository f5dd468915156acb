import numpy as np
import pytest

from anthrotap.body import farthest_point_sampling


def test_model_shapes(body):
    assert body.n_vertices == 13718 and body.n_bones == 104
    assert body.faces.shape[1] == 3 and body.faces.max() < body.n_vertices


def test_rest_mesh_upright_facing_camera(body):
    rest = body.rest_vertices
    height = rest[:, 1].max() - rest[:, 1].min()
    assert 1.4 < height < 2.0  # metres
    head = rest[:, 1].argmin()  # y down: the top of the head has the smallest y
    nose_side = rest[np.abs(rest[:, 1] - rest[head, 1]) < 0.25]
    assert nose_side[:, 2].min() < rest[head, 2]  # the face points towards the camera (-z)


def test_translation_and_orientation(body):
    pose = np.zeros((2, body.n_bones, 3), np.float32)
    orient = np.array([[0, 0, 0], [0, np.pi, 0]], np.float32)
    transl = np.array([[0, 0, 4], [1, 0, 4]], np.float32)
    v = body.posed_vertices(pose, global_orient=orient, transl=transl)
    np.testing.assert_allclose(v[0], body.rest_vertices + [0, 0, 4], atol=1e-5)
    turned = body.rest_vertices * [-1, 1, -1] + [1, 0, 4]  # half turn about the vertical axis
    np.testing.assert_allclose(v[1], turned, atol=1e-4)


def test_pose_moves_only_the_posed_limb(body):
    pose = np.zeros((1, body.n_bones, 3), np.float32)
    pose[0, body.bone_index("lowerarm01.L"), 1] = 0.8
    moved = np.linalg.norm(body.posed_vertices(pose)[0] - body.rest_vertices, axis=1) > 1e-3
    assert 0 < moved.mean() < 0.2


def test_farthest_point_sampling_spreads(body):
    ids = farthest_point_sampling(body.rest_vertices, 200)
    assert len(set(ids.tolist())) == 200
    pts = body.rest_vertices[ids]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(200) * 9
    rand = body.rest_vertices[np.random.default_rng(0).choice(body.n_vertices, 200, replace=False)]
    dr = np.linalg.norm(rand[:, None] - rand[None], axis=-1) + np.eye(200) * 9
    assert d.min(1).mean() > 1.5 * dr.min(1).mean()  # far more even than random picks


def test_sampling_bounds():
    with pytest.raises(ValueError, match="n"):
        farthest_point_sampling(np.zeros((5, 3)), 6)
