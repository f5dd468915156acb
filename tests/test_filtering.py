import numpy as np
import pytest

from anthrotap.filtering import FilterParams, filter_tracks, training_visibility

H, W = 20, 30


def uniform_flows(T, d=(2.0, 1.0)):
    fwd = np.zeros((T - 1, H, W, 2), np.float32)
    fwd[...] = d
    return fwd, -fwd


def moving_track(T, start=(5.0, 5.0), d=(2.0, 1.0)):
    return np.array(start) + np.arange(T)[:, None] * np.array(d)


def run(tracks, fwd, bwd, tracked=None, visible=None, **params):
    N, T = tracks.shape[:2]
    tracked = np.ones((N, T), bool) if tracked is None else tracked
    visible = np.ones((N, T), bool) if visible is None else visible
    return filter_tracks(tracks, tracked, visible, fwd, bwd, FilterParams(**params))


def test_track_following_the_flow_is_kept_whole():
    T = 5
    fwd, bwd = uniform_flows(T)
    r = run(moving_track(T)[None], fwd, bwd)
    assert r.reliable.all() and not r.erroneous.any()
    assert r.ratio[0] == pytest.approx(0.0) and r.keep[0] and r.valid_transition.all()


def test_normalised_distance_threshold_by_hand():
    # dH = (3, 0), xi = (1, 0): L = min(3, 1) + 0.5 = 1.5, ||dH - xi|| / L = 2 / 1.5 = 1.33
    fwd, bwd = uniform_flows(2, (1.0, 0.0))
    tracks = np.array([[[5.0, 5.0], [8.0, 5.0]]])
    assert run(tracks, fwd, bwd, tau_dist=1.0, eps_norm=0.5).erroneous[0, 0]
    assert not run(tracks, fwd, bwd, tau_dist=1.4, eps_norm=0.5).erroneous[0, 0]


def test_spike_flags_both_adjacent_transitions():
    T = 8
    fwd, bwd = uniform_flows(T)
    track = moving_track(T)
    track[3] += (5.0, -4.0)  # one frame of gross mesh error
    r = run(track[None], fwd, bwd)
    np.testing.assert_array_equal(r.erroneous[0], [0, 0, 1, 1, 0, 0, 0])
    assert r.ratio[0] == pytest.approx(2 / 7, rel=1e-5) and r.keep[0]
    np.testing.assert_array_equal(r.valid_transition[0], [1, 1, 0, 0, 1, 1, 1])
    label = training_visibility(r, np.ones((1, T), bool), np.ones((1, T), bool))
    np.testing.assert_array_equal(label[0], [1, 1, 0, 0, 0, 1, 1, 1])


def test_scene_occluder_rejects_track():
    # a static occluder (zero flow) covers the region where the mesh says the point moves
    T = 6
    fwd = np.zeros((T - 1, H, W, 2), np.float32)
    bwd = np.zeros_like(fwd)
    r = run(moving_track(T)[None], fwd, bwd)
    assert r.reliable.all() and r.erroneous.all()
    assert r.ratio[0] == pytest.approx(1.0, abs=1e-5) and not r.keep[0]
    assert not r.valid_transition.any()


def test_inconsistent_flow_is_unreliable_and_not_counted():
    T = 5
    fwd, _ = uniform_flows(T)
    bwd = np.zeros_like(fwd)  # forward-backward check fails: ||xi + zeta|| = ||(2, 1)||
    track = moving_track(T)
    track[2:] += 10.0  # mesh jumps: erroneous, but the flow cannot be trusted there
    r = run(track[None], fwd, bwd, min_checked=0)  # the paper's rule alone
    assert not r.reliable.any()
    assert r.erroneous[0, 1]
    assert r.ratio[0] == 0.0 and r.keep[0]
    assert not r.valid_transition[0, 1]  # an erroneous transition stays invalid in a kept track
    assert not run(track[None], fwd, bwd).keep[0]  # by default a track the flow never checked is dropped


def test_garbage_video_yields_no_kept_or_exported_tracks(body):
    """True meshes over a video of noise: the flow confirms nothing, so nothing is kept or exported.
    (Over a blank video, still points agree with the zero flow and pass: the flow check cannot
    tell texture-less frames; no detector finds people there, so only precomputed meshes can.)"""
    from anthrotap.export import select_trainable_tracks
    from anthrotap.filtering import training_visibility
    from anthrotap.flow import compute_flows
    from anthrotap.pipeline import project_tracks, sample_track_vertices, visibility_sequence
    from anthrotap.synth import SceneConfig, generate_scene

    scene = generate_scene(SceneConfig(n_people=2, n_frames=20, seed=4), body)
    ids = sample_track_vertices(body.rest_vertices)
    tracked = np.ones(scene.vertices.shape[:2], bool)
    p = project_tracks(scene.vertices, tracked, ids, scene.intrinsics)
    vis = visibility_sequence(scene.vertices, tracked, scene.faces, ids) & p.in_view
    rng = np.random.default_rng(0)
    fwd, bwd = compute_flows(rng.integers(0, 255, (20, 360, 640, 3), dtype=np.uint8))  # new noise each frame
    r = filter_tracks(p.tracks, p.tracked, vis, fwd, bwd)
    assert r.keep.mean() <= 0.05, r.keep.mean()
    assert not select_trainable_tracks(training_visibility(r, p.tracked, vis)).any()
    assert run(p.tracks, fwd, bwd, p.tracked, vis, min_checked=0).keep.mean() > 0.5  # the paper's rule alone keeps most


def test_delta_cons_threshold():
    T = 3
    fwd, bwd = uniform_flows(T)
    bwd = bwd + np.float32(0.6)  # ||xi + zeta|| = 0.85
    track = moving_track(T)[None]
    assert run(track, fwd, bwd, delta_cons=1.0).reliable.all()
    assert not run(track, fwd, bwd, delta_cons=0.5).reliable.any()


def test_outside_image_is_unreliable():
    T = 3
    fwd, bwd = uniform_flows(T)
    track = moving_track(T, start=(W - 1.5, 5.0))[None]  # x_t + xi leaves the image
    assert not run(track, fwd, bwd).reliable.any()


def test_untracked_frames_break_transitions():
    T = 5
    fwd, bwd = uniform_flows(T)
    track = moving_track(T)
    track[2] = np.nan
    tracked = np.ones((1, T), bool)
    tracked[0, 2] = False
    r = run(track[None], fwd, bwd, tracked=tracked)
    np.testing.assert_array_equal(r.exists[0], [1, 0, 0, 1])
    assert not r.erroneous.any() and not r.reliable[0, 1:3].any()
    np.testing.assert_array_equal(r.valid_transition[0], [1, 0, 0, 1])


def test_ratio_counts_only_visible_reliable_transitions():
    T = 6
    fwd, bwd = uniform_flows(T)
    track = moving_track(T)
    track[4:] += 6.0  # transition 3 erroneous (only one)
    visible = np.ones((1, T), bool)
    r = run(track[None], fwd, bwd, visible=visible)
    assert r.ratio[0] == pytest.approx(1 / 5, rel=1e-5)
    visible[0, 3] = False  # the erroneous transition starts at an occluded frame
    r = run(track[None], fwd, bwd, visible=visible)
    assert r.ratio[0] == pytest.approx(0.0) and r.erroneous[0, 3]


def test_tracks_are_independent_and_permutable(rng):
    T, N = 6, 12
    fwd = rng.normal(0, 2, (T - 1, H, W, 2)).astype(np.float32)
    bwd = rng.normal(0, 2, (T - 1, H, W, 2)).astype(np.float32)
    tracks = rng.uniform(2, 17, (N, T, 2))
    visible = rng.uniform(size=(N, T)) > 0.3
    r = run(tracks, fwd, bwd, visible=visible)
    perm = rng.permutation(N)
    rp = run(tracks[perm], fwd, bwd, visible=visible[perm])
    for a, b in zip(r, rp):
        np.testing.assert_array_equal(np.asarray(a)[perm], b)


def test_shape_errors_name_the_argument():
    fwd, bwd = uniform_flows(4)
    with pytest.raises(ValueError, match="flow_fwd"):
        filter_tracks(np.zeros((2, 5, 2)), np.ones((2, 5), bool), np.ones((2, 5), bool), fwd, bwd)
    with pytest.raises(ValueError, match="tracked"):
        filter_tracks(np.zeros((2, 4, 2)), np.ones((3, 4), bool), np.ones((2, 4), bool), fwd, bwd)


def test_params_are_validated():
    with pytest.raises(ValueError, match="tau_ratio"):
        FilterParams(tau_ratio=2.0)
    with pytest.raises(ValueError, match="extra"):
        FilterParams(tau=1.0)


def test_invalid_needs_reliable_keeps_transitions_the_flow_cannot_judge():
    """A mesh step that disagrees with a flow that fails its forward-backward check: the
    paper's rule drops it, ``invalid_needs_reliable`` keeps it (c = 0 there)."""
    T = 8
    fwd, bwd = uniform_flows(T)
    bwd[4] = 0.0  # pair 4: the backward flow does not return -> c = 0 everywhere in that pair
    track = moving_track(T)
    track[5:] += (3.0, 0.0)  # the mesh jumps between frames 4 and 5
    paper = run(track[None], fwd, bwd)
    assert paper.erroneous[0, 4] and not paper.reliable[0, 4]
    assert paper.keep[0] and not paper.valid_transition[0, 4]
    lenient = run(track[None], fwd, bwd, invalid_needs_reliable=True)
    assert lenient.keep[0] and lenient.valid_transition[0].all()
    label = training_visibility(lenient, np.ones((1, T), bool), np.ones((1, T), bool))
    assert label.all()
    assert not training_visibility(paper, np.ones((1, T), bool), np.ones((1, T), bool))[0, 4:6].any()


def test_flows_sampled_along_tracks_by_hand_and_filtered_from_them():
    """What the pipeline caches (the flows at the track points) and the filter run on it alone."""
    from anthrotap.filtering import TrackFlow, filter_track_flows, sample_track_flows

    T = 4
    fwd, bwd = uniform_flows(T, (2.0, 1.0))
    bwd = bwd.copy()
    bwd[:, :, 20:] = (-2.0, 3.0)  # right part of the image: inconsistent backward flow
    tracks = np.stack([moving_track(T, (5.0, 5.0)), moving_track(T, (25.0, 5.0)), moving_track(T, (29.5, 5.0))])
    tracked = np.ones((3, T), bool)
    tracked[0, 2] = False  # transitions 1 and 2 of track 0 do not exist
    s = sample_track_flows(tracks, tracked, fwd, bwd)
    assert s.forward.shape == (3, T - 1, 2) and s.forward.dtype == np.float32
    np.testing.assert_array_equal(s.forward[0], [[2.0, 1.0], [0.0, 0.0], [0.0, 0.0]])  # none: zeros
    np.testing.assert_array_equal(s.backward[1], [[-2.0, 3.0]] * 3)  # sampled at x + xi, in the right part
    assert s.inside[0].tolist() == [True, False, False]
    assert s.inside[1].tolist() == [True, True, False]  # x + xi = 31 > W - 1 at the last transition
    assert not s.inside[2].any()  # x + xi leaves the image at once (31.5)
    r = filter_track_flows(tracks, tracked, np.ones((3, T), bool), s, FilterParams())
    assert r.reliable.tolist() == [[True, False, False], [False] * 3, [False] * 3]
    assert not r.erroneous.any()  # every track moves with the forward flow
    assert r.keep.tolist() == [True, False, False]  # tracks 1 and 2: nothing confirmed them (min_checked)
    with pytest.raises(Exception, match="samples.forward"):
        filter_track_flows(tracks, tracked, np.ones((3, T), bool), TrackFlow(s.forward[:, :2], s.backward, s.inside))
