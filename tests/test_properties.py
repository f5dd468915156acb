"""Property tests (hypothesis) of the algorithms: invariances and the filter's guarantees."""

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from anthrotap.filtering import FilterParams, filter_tracks
from anthrotap.metrics import trajectory_complexity, trajectory_diversity, trajectory_complexity_per_track
from anthrotap.visibility import visible

H, W = 24, 32
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def scenes(draw):
    """Random tracks, masks and smooth-ish flows on a small image."""
    seed = draw(st.integers(0, 2 ** 31 - 1))
    rng = np.random.default_rng(seed)
    N, T = draw(st.integers(1, 12)), draw(st.integers(2, 8))
    tracks = rng.uniform([-2, -2], [W + 1, H + 1], (N, T, 2)).astype(np.float32)
    tracked = rng.uniform(size=(N, T)) < 0.9
    vis = tracked & (rng.uniform(size=(N, T)) < 0.8)
    fwd = rng.normal(0, 1.5, (T - 1, H, W, 2)).astype(np.float32)
    bwd = (-fwd + rng.normal(0, 0.5, fwd.shape)).astype(np.float32)
    params = FilterParams(tau_dist=draw(st.sampled_from([0.5, 1.0, 2.0])),
                          tau_ratio=draw(st.sampled_from([0.2, 0.5, 0.9])))
    return tracks, tracked, vis, fwd, bwd, params, rng


@SETTINGS
@given(scenes())
def test_filter_never_keeps_an_erroneous_or_missing_transition(scene):
    tracks, tracked, vis, fwd, bwd, params, _ = scene
    r = filter_tracks(tracks, tracked, vis, fwd, bwd, params)
    assert not (r.valid_transition & r.erroneous).any()
    assert not (r.valid_transition & ~r.keep[:, None]).any()
    assert not (r.valid_transition & ~(tracked[:, :-1] & tracked[:, 1:])).any()
    # looser thresholds never drop a track, stricter never add one
    loose = filter_tracks(tracks, tracked, vis, fwd, bwd, params.model_copy(update={"tau_ratio": 1.0}))
    strict = filter_tracks(tracks, tracked, vis, fwd, bwd, params.model_copy(update={"tau_ratio": 0.0}))
    assert not (r.keep & ~loose.keep).any() and not (strict.keep & ~r.keep).any()
    # a track kept at tau_ratio 0 has no erroneous transition where it is visible with reliable flow
    assert not (strict.keep[:, None] & strict.erroneous & strict.reliable & vis[:, :-1] & strict.exists).any()
    # and with min_checked above the transitions a video has, nothing is kept
    none = filter_tracks(tracks, tracked, vis, fwd, bwd, params.model_copy(update={"min_checked": len(vis[0])}))
    assert not none.keep.any()


@SETTINGS
@given(scenes())
def test_permuting_tracks_permutes_the_filter_results(scene):
    tracks, tracked, vis, fwd, bwd, params, rng = scene
    perm = rng.permutation(len(tracks))
    a = filter_tracks(tracks, tracked, vis, fwd, bwd, params)
    b = filter_tracks(tracks[perm], tracked[perm], vis[perm], fwd, bwd, params)
    for name in ("reliable", "erroneous", "keep", "valid_transition"):
        np.testing.assert_array_equal(getattr(a, name)[perm], getattr(b, name))
    np.testing.assert_allclose(a.ratio[perm], b.ratio)


@SETTINGS
@given(st.integers(0, 2 ** 31 - 1), st.floats(-50, 50), st.floats(-50, 50))
def test_complexity_ignores_translation_and_diversity_a_common_one(seed, dx, dy):
    rng = np.random.default_rng(seed)
    N, T = 6, 12
    tracks = np.cumsum(rng.normal(0, 2, (N, T, 2)), axis=1) + rng.uniform(0, 100, (N, 1, 2))
    vis = rng.uniform(size=(N, T)) < 0.85
    size = (120, 160)
    shift = np.array([dx, dy])
    np.testing.assert_allclose(trajectory_complexity_per_track(tracks + shift, vis, size),
                               trajectory_complexity_per_track(tracks, vis, size), atol=1e-9, equal_nan=True)
    one = tracks.copy()
    one[0] += shift  # translating a single track leaves its own complexity unchanged too
    np.testing.assert_allclose(trajectory_complexity_per_track(one, vis, size)[0],
                               trajectory_complexity_per_track(tracks, vis, size)[0], atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(trajectory_diversity(tracks + shift, vis, size), trajectory_diversity(tracks, vis, size),
                               atol=1e-9, equal_nan=True)
    c1, c2 = trajectory_complexity(tracks + shift, vis, size), trajectory_complexity(tracks, vis, size)
    assert (np.isnan(c1) and np.isnan(c2)) or abs(c1 - c2) < 1e-9


def _box(centre, size):
    """A closed box mesh: (8, 3) vertices, (12, 3) faces."""
    c = np.asarray(centre, float)
    s = np.asarray(size, float) / 2
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * s + c
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


@settings(max_examples=30, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(2, 6), st.floats(-3, 3), st.floats(-3, 3), st.floats(2, 8))
def test_a_mesh_alone_in_the_scene_depends_only_on_itself(x, y, z, ox, oy, oz):
    # not where a side face's plane passes through the camera centre (x = +-0.3, y = +-0.4): the
    # rays to its corners then lie in the face's plane, and Embree's float32 answer for such a
    # ray changes with the rest of the scene (x = -0.3: the two far corners at x = 0 hidden
    # alone, shown beside a box 40 m away). The float64 torch backend hides them both ways, and
    # moving the box by 1e-6 m along x ends the disagreement (measured).
    assume(min(abs(x - 0.3), abs(x + 0.3), abs(y - 0.4), abs(y + 0.4)) > 1e-6)
    verts, faces = _box((x, y, z), (0.6, 0.8, 0.5))
    alone = visible(verts[None], faces)[0]
    other, _ = _box((ox, oy, oz), (0.5, 0.5, 0.5))
    both = visible(np.stack([verts, other]), faces)
    far = visible(np.stack([verts, other + [40.0, 0.0, 0.0]]), faces)  # the other person out of the way
    np.testing.assert_array_equal(far[0], alone)
    assert (both[0] <= alone).all()  # another person can only hide vertices, never reveal them
    assert alone.any() and not alone.all()  # a closed box shows some corners and hides others
