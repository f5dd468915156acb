"""Left/right repair on person tracks whose labels were swapped by construction."""

import numpy as np
import pytest

from anthrotap.camera import project
from anthrotap.mesh.keypoints import KeypointModel
from anthrotap.mesh.landmarks import BLAZEPOSE_NAMES, BLAZEPOSE_TO_FIT
from anthrotap.mesh.orientation import LABELLINGS, OrientationConfig, labelling_permutations, repair_left_right
from anthrotap.mesh.track import PersonTracks
from anthrotap.synth import SceneConfig, generate_scene


@pytest.fixture(scope="module")
def true_tracks(body):
    """BlazePose-33 tracks of a 2-person 10 fps scene from the scene's exact keypoints (the 21
    the body model regresses; the other 12 landmarks are absent), world landmarks hip-centred."""
    scene = generate_scene(SceneConfig(n_people=2, n_frames=40, fps=10.0, seed=4), body)
    km = KeypointModel(body)
    P, T = scene.vertices.shape[:2]
    k3 = np.stack([km.from_vertices(scene.vertices[p]) for p in range(P)])  # (P, T, 21, 3)
    k2, _ = project(k3, scene.intrinsics)
    hips = [BLAZEPOSE_NAMES.index("left_hip"), BLAZEPOSE_NAMES.index("right_hip")]
    kp = np.full((P, T, 33, 2), np.nan, np.float32)
    world = np.full((P, T, 33, 3), np.nan, np.float32)
    conf = np.zeros((P, T, 33), np.float32)
    kp[:, :, BLAZEPOSE_TO_FIT], world[:, :, BLAZEPOSE_TO_FIT], conf[:, :, BLAZEPOSE_TO_FIT] = k2, k3, 0.9
    world -= world[:, :, hips].mean(2, keepdims=True)
    observed = np.ones((P, T), bool)
    observed[1, 25:28] = False  # a gap: the repair works across it
    kp[1, 25:28], world[1, 25:28], conf[1, 25:28] = np.nan, np.nan, 0
    return PersonTracks(kp, conf, world, observed, np.zeros((P, T), bool))


def _swap(tracks, p, frames, labelling):
    perm = labelling_permutations()[LABELLINGS.index(labelling)]
    out = PersonTracks(tracks.keypoints.copy(), tracks.confidence.copy(), tracks.world.copy(),
                       tracks.observed.copy(), tracks.bridged.copy())
    out.keypoints[p, frames] = tracks.keypoints[p, frames][:, perm]
    out.confidence[p, frames] = tracks.confidence[p, frames][:, perm]
    w = tracks.world[p, frames][:, perm].copy()
    if labelling == "turned":  # the detector took the person for facing the other way
        w[..., 2] *= -1
    out.world[p, frames] = w
    return out


def test_permutations_are_involutions_on_named_sides():
    perm = labelling_permutations()
    for s in range(4):
        assert (perm[s][perm[s]] == np.arange(33)).all()
    name = lambda s, n: BLAZEPOSE_NAMES[perm[s, BLAZEPOSE_NAMES.index(n)]]
    assert name(1, "left_shoulder") == "right_shoulder" and name(1, "nose") == "nose"
    assert name(2, "left_knee") == "right_knee" and name(2, "left_hip") == "left_hip"
    assert name(3, "left_wrist") == "right_wrist" and name(3, "left_shoulder") == "left_shoulder"


def test_true_labels_are_left_alone(true_tracks):
    repaired, stats = repair_left_right(true_tracks)
    assert sum(stats["relabelled_frames"].values()) == 0
    np.testing.assert_array_equal(repaired.keypoints, true_tracks.keypoints)


@pytest.mark.parametrize("labelling, p, frames", [("turned", 0, slice(8, 20)), ("legs_swapped", 1, slice(12, 23)),
                                                  ("arms_swapped", 0, slice(30, 36))])
def test_swapped_runs_are_put_back(true_tracks, labelling, p, frames):
    swapped = _swap(true_tracks, p, frames, labelling)
    repaired, stats = repair_left_right(swapped)
    n = int(true_tracks.observed[p, frames].sum())
    assert stats["relabelled_frames"][labelling] == n
    np.testing.assert_array_equal(repaired.keypoints, true_tracks.keypoints)
    np.testing.assert_allclose(np.nan_to_num(repaired.world), np.nan_to_num(true_tracks.world), atol=1e-6)
    off, _ = repair_left_right(swapped, OrientationConfig(enabled=False))
    np.testing.assert_array_equal(off.keypoints, swapped.keypoints)


def test_a_limb_never_seen_confidently_repairs_without_warnings(true_tracks):
    """A track whose arms are never confident (a person cut at the waist, a bad clip) has no typical
    arm length: the repair skips that term quietly instead of warning into the run log."""
    import warnings

    unseen = [BLAZEPOSE_NAMES.index(f"{s}_{j}") for s in ("left", "right") for j in ("elbow", "wrist")]
    tracks = _swap(true_tracks, 0, slice(0, 0), "as_detected")
    tracks.confidence[:, :, unseen] = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        repaired, stats = repair_left_right(tracks)
    assert sum(stats["relabelled_frames"].values()) == 0
    np.testing.assert_array_equal(repaired.keypoints, tracks.keypoints)
