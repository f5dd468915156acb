"""Lazily posed vertices equal posing everything at once, for every access the stages use."""

import numpy as np

from anthrotap.body import PHENOTYPE_LABELS
from anthrotap.camera import Intrinsics
from anthrotap.pipeline import project_tracks, visibility_sequence
from anthrotap.mesh.posed_vertices import PosedVertices, vertex_windows


def test_lazy_posing_matches_posing_all_at_once(body):
    P, T, J = 2, 11, body.n_bones
    rng = np.random.default_rng(3)
    body_pose = (0.2 * rng.standard_normal((P, T, J, 3))).astype(np.float32)
    shape = np.full((P, len(PHENOTYPE_LABELS)), 0.5, np.float32)
    orient = np.zeros((P, T, 3), np.float32)
    transl = np.stack([np.array([x, 0.0, 5.0], np.float32) + 0.01 * np.arange(T, dtype=np.float32)[:, None]
                       for x in (-0.4, 0.4)])
    tracked = np.ones((P, T), bool)
    tracked[1, 4:7] = False
    lazy = PosedVertices(body, body_pose, shape, orient, transl, tracked, window=4)
    full = np.full(lazy.shape, np.nan, np.float32)
    for p in range(P):
        ts = np.flatnonzero(tracked[p])
        full[p, ts] = body.posed_vertices(body_pose[p, ts], shape[p:p + 1], orient[p, ts], transl[p, ts])

    np.testing.assert_allclose(np.asarray(lazy), full, atol=1e-5)
    np.testing.assert_allclose(lazy[:, 5], full[:, 5], atol=1e-5)
    np.testing.assert_allclose(lazy[1, 3], full[1, 3], atol=1e-5)
    np.testing.assert_allclose(lazy[np.array([1]), 9], full[[1], 9], atol=1e-5)
    np.testing.assert_allclose(lazy[:, 2:9, 100:110], full[:, 2:9, 100:110], atol=1e-5)
    assert np.isnan(lazy[1, 5]).all()
    assert [(a, b) for a, b, _ in vertex_windows(lazy)] == [(0, 4), (4, 8), (8, 11)]

    K = Intrinsics.default(640, 360)
    ids = np.arange(0, lazy.shape[2], 97)
    a, b = project_tracks(lazy, tracked, ids, K), project_tracks(full, tracked, ids, K)
    np.testing.assert_allclose(a.tracks, b.tracks, atol=1e-3)
    np.testing.assert_array_equal(a.in_view, b.in_view)
    vis = visibility_sequence(lazy, tracked, body.faces, ids)
    np.testing.assert_array_equal(vis, visibility_sequence(full, tracked, body.faces, ids))
    assert vis[:len(ids)].any() and not vis.all()  # people side by side: some points hidden, most seen


def test_skinning_some_vertices_matches_posing_the_whole_mesh(body):
    # shapes, turns and poses away from the defaults: every term of the skinning is exercised
    from anthrotap.mesh.posed_vertices import vertex_subset

    P, T, J = 2, 7, body.n_bones
    rng = np.random.default_rng(11)
    body_pose = (0.4 * rng.standard_normal((P, T, J, 3))).astype(np.float32)
    shape = rng.uniform(0.05, 0.95, (P, len(PHENOTYPE_LABELS))).astype(np.float32)
    orient = rng.normal(0, 1.0, (P, T, 3)).astype(np.float32)
    transl = np.tile(np.float32([0.3, -0.2, 4.0]), (P, T, 1))
    tracked = rng.random((P, T)) < 0.8
    tracked[0, 0] = True
    ids = rng.choice(body.n_vertices, 250, replace=False)
    lazy = PosedVertices(body, body_pose, shape, orient, transl, tracked)
    sub = lazy.subset(ids)
    assert sub.shape == (P, T, len(ids), 3) and sub.dtype == np.float32
    for p in range(P):
        ts = np.flatnonzero(tracked[p])
        whole = body.posed_vertices(body_pose[p, ts], shape[p:p + 1], orient[p, ts], transl[p, ts])[:, ids]
        np.testing.assert_allclose(sub[p, ts], whole, atol=1e-5)
    assert np.isnan(sub[~tracked]).all() and np.isfinite(sub[tracked]).all()
    np.testing.assert_allclose(vertex_subset(np.asarray(lazy), ids), sub, atol=1e-5)  # an array: indexed
