import numpy as np
import pytest

from anthrotap.visibility import visible

BACKENDS = ["embree", "torch"]
TRI = np.array([[0, 1, 2]])


def blocker(z, half=1.0):
    """A big triangle facing the camera at depth z covering the optical axis."""
    return np.array([[-half, -half, z], [3 * half, -half, z], [-half, 3 * half, z]], float)


@pytest.mark.parametrize("backend", BACKENDS)
class TestHandMade:
    def test_vertex_behind_a_triangle_is_hidden(self, backend):
        front = blocker(2.0)[None]  # person 0: the blocker
        back = blocker(4.0, 0.2)[None]  # person 1: a small triangle behind it
        vis = visible(np.concatenate([front, back]), TRI, backend=backend)
        assert vis[0].all()  # the blocker's own corners are visible
        assert not vis[1].any()

    def test_two_sided(self, backend):
        front = blocker(2.0)[[0, 2, 1]][None]  # reversed winding
        back = blocker(4.0, 0.2)[None]
        assert not visible(np.concatenate([front, back]), TRI, backend=backend)[1].any()

    def test_behind_camera_is_not_visible(self, backend):
        tri = blocker(-3.0)[None]
        assert not visible(tri, TRI, backend=backend).any()

    def test_eps_hit(self, backend):
        # a blocker plane crosses the ray to vertex 0 exactly 5 mm before the vertex: the ray
        # (0.1, 0.1, 3.0) * s, |.| = 3.00333 m, reaches the plane z = 3.0 * (1 - 0.005 / 3.00333) at
        # s = 1 - 0.005 / 3.00333, i.e. 5.0 mm short of the vertex
        target = np.array([[0.1, 0.1, 3.0], [0.2, 0.1, 3.0], [0.1, 0.2, 3.0]])
        hit = target[0] * (1 - 0.005 / np.sqrt(0.1 ** 2 + 0.1 ** 2 + 3.0 ** 2))
        big = hit + np.array([[-0.05, -0.05, 0.0], [0.1, -0.05, 0.0], [-0.05, 0.1, 0.0]])  # contains ``hit``
        verts = np.stack([target, big])
        assert not visible(verts, TRI, eps_hit=1e-4, backend=backend)[0, 0]
        assert visible(verts, TRI, eps_hit=1e-2, backend=backend)[0, 0]

    def test_extra_triangles_block_but_are_not_queried(self, backend):
        person = blocker(4.0, 0.2)[None]
        assert visible(person, TRI, backend=backend).all()
        assert not visible(person, TRI, backend=backend, extra_triangles=blocker(2.0)[None]).any()

    def test_query_indices(self, backend):
        verts = np.concatenate([blocker(2.0)[None], blocker(4.0, 0.2)[None]])
        vis = visible(verts, TRI, backend=backend, query_indices=[2])
        assert vis.shape == (2, 1) and vis[0, 0] and not vis[1, 0]


def test_input_errors():
    with pytest.raises(ValueError, match="vertices"):
        visible(np.zeros((3, 3)), TRI)
    with pytest.raises(ValueError, match="faces"):
        visible(np.ones((1, 3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(ValueError, match="NaN"):
        visible(np.full((1, 3, 3), np.nan), TRI)
    with pytest.raises(ValueError, match="backend"):
        visible(np.ones((1, 3, 3)), TRI, backend="optix")


@pytest.fixture(scope="module")
def three_people(body):
    rng = np.random.default_rng(3)
    pose = (rng.standard_normal((3, body.n_bones, 3)) * 0.15).astype(np.float32)
    transl = np.array([[-0.3, 0.0, 4.0], [0.1, 0.1, 4.8], [0.5, -0.1, 5.5]], np.float32)
    orient = np.array([[0, 0.5, 0], [0, -0.3, 0], [0, 3.0, 0]], np.float32)
    return body.posed_vertices(pose, global_orient=orient, transl=transl)


def test_backends_agree_on_multi_person_scene(body, three_people):
    ids = np.arange(0, body.n_vertices, 3)
    a = visible(three_people, body.faces, backend="embree", query_indices=ids)
    b = visible(three_people, body.faces, backend="torch", query_indices=ids)
    assert 0.2 < a.mean() < 0.7  # a real mix of visible and hidden vertices
    assert (a == b).mean() >= 0.9999
    # occlusion between people happens: person 1 stands behind person 0
    alone = visible(three_people[1:2], body.faces, query_indices=ids)
    assert (alone & ~a[1:2]).sum() > 50


def test_naive_all_pairs_equals_tiled(body, three_people):
    ids = np.arange(0, body.n_vertices, 97)
    tiled = visible(three_people, body.faces, backend="torch", query_indices=ids, tiles=32)
    naive = visible(three_people, body.faces, backend="torch", query_indices=ids, tiles=1)
    np.testing.assert_array_equal(tiled, naive)


def test_mesh_alone_depends_only_on_itself(body, three_people):
    ids = np.arange(0, body.n_vertices, 11)
    alone = visible(three_people[:1], body.faces, query_indices=ids)
    far_away = three_people[1:] + np.array([50.0, 0, 0], np.float32)
    together = visible(np.concatenate([three_people[:1], far_away]), body.faces, query_indices=ids)
    np.testing.assert_array_equal(alone[0], together[0])
