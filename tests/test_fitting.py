"""Body keypoints (exact LBS shortcut) and Anny fitting on exact synthetic keypoints."""

import dataclasses

import numpy as np
import pytest
import torch

from anthrotap.mesh.keypoints import KeypointModel
from anthrotap.camera import project
from anthrotap.mesh.fit import FitConfig, explained_frames, fit_people, unexplained_tracks
from anthrotap.mesh.landmarks import (BLAZEPOSE_NAMES, BLAZEPOSE_OFFSETS_M, BLAZEPOSE_TO_COCO, BLAZEPOSE_TO_FIT, COCO_FLIP,
                                      COCO_NAMES, FIT_NAMES)
from anthrotap.synth import SceneConfig, generate_scene


def test_landmark_maps_name_the_same_points():
    assert [BLAZEPOSE_NAMES[i] for i in BLAZEPOSE_TO_COCO] == list(COCO_NAMES)
    assert BLAZEPOSE_NAMES[BLAZEPOSE_TO_FIT[FIT_NAMES.index("left_big_toe")]] == "left_foot_index"
    assert COCO_NAMES[COCO_FLIP[COCO_NAMES.index("left_knee")]] == "right_knee"
    assert (COCO_FLIP[COCO_FLIP] == np.arange(17)).all()


@pytest.fixture(scope="module")
def keypoint_model(body):
    return KeypointModel(body)


def test_fast_keypoints_equal_the_full_mesh_regressor(body, keypoint_model, rng):
    B = 3
    pose = (rng.normal(size=(B, body.n_bones, 3)) * 0.3).astype(np.float32)
    phen = rng.uniform(0.1, 0.9, (B, 6)).astype(np.float32)
    orient = rng.normal(size=(B, 3)).astype(np.float32)
    transl = rng.normal(size=(B, 3)).astype(np.float32)
    reference = keypoint_model.from_vertices(body.posed_vertices(pose, phen, orient, transl))
    coeffs, rest = keypoint_model.shape_coefficients(torch.from_numpy(phen))
    fast = keypoint_model.keypoints(torch.from_numpy(pose), coeffs, rest, torch.from_numpy(orient),
                                    torch.from_numpy(transl)).numpy()
    np.testing.assert_allclose(fast, reference, atol=5e-5)  # metres; float32 sums in another order


def test_pruned_chain_equals_the_full_chain(body, keypoint_model, rng):
    """Posing only the fitted bones through the pruned chain gives the keypoints (and silhouette
    vertices) of Anny's own 104-bone chain with the other bones at rest; the caller's bone order
    is kept; a full-length pose is refused."""
    from anthrotap.mesh.fit import POSE_STD

    bones = [body.bone_index(b) for b in POSE_STD][::-1]  # not in chain order
    B = 4
    sub = (rng.normal(size=(B, len(bones), 3)) * 0.5).astype(np.float32)
    pose = np.zeros((B, body.n_bones, 3), np.float32)
    pose[:, bones] = sub
    phen = torch.from_numpy(rng.uniform(0.1, 0.9, (B, 6)).astype(np.float32))
    orient = torch.from_numpy(rng.normal(size=(B, 3)).astype(np.float32))
    ids = np.arange(0, body.n_vertices, 997)
    for full, pruned in ((keypoint_model, KeypointModel(body, active_bones=bones)),
                         (KeypointModel.for_vertices(body, ids), KeypointModel.for_vertices(body, ids, active_bones=bones))):
        c, r = full.shape_coefficients(phen)
        cp, rp = pruned.shape_coefficients(phen)
        assert cp.shape[2] == len(bones) + 1 < c.shape[2]
        expected = full.keypoints(torch.from_numpy(pose), c, r, orient).numpy()
        got = pruned.keypoints(torch.from_numpy(sub), cp, rp, orient).numpy()
        np.testing.assert_allclose(got, expected, atol=5e-6)  # metres
    with pytest.raises(ValueError, match="active bones"):
        pruned.keypoints(torch.from_numpy(pose), cp, rp, orient)
    with pytest.raises(ValueError, match="active_bones"):
        KeypointModel(body, active_bones=[0, 1])


def test_rows_sharing_shapes_match_the_full_mesh(body, keypoint_model, rng):
    """``points(..., shape_index=)`` (one matrix product per shape, rows in any order) gives each
    row the keypoints of its own shape's full skinned mesh."""
    from anthrotap.mesh.fit import POSE_STD

    bones = [body.bone_index(b) for b in POSE_STD]
    pruned = KeypointModel(body, active_bones=bones)
    shapes = rng.uniform(0.1, 0.9, (3, 6)).astype(np.float32)
    which = np.array([2, 0, 0, 1, 2, 1, 0])  # unsorted, every shape used
    B = len(which)
    sub = (rng.normal(size=(B, len(bones), 3)) * 0.4).astype(np.float32)
    pose = np.zeros((B, body.n_bones, 3), np.float32)
    pose[:, bones] = sub
    orient = rng.normal(size=(B, 3)).astype(np.float32)
    transl = rng.normal(size=(B, 3)).astype(np.float32) + [0, 0, 4]
    reference = keypoint_model.from_vertices(body.posed_vertices(pose, shapes[which], orient, transl))
    coeffs, E = pruned.shape_coefficients(torch.from_numpy(shapes))
    index = torch.from_numpy(which)
    got = pruned.points(pruned.bone_transforms(torch.from_numpy(sub), E[index]), coeffs,
                        torch.from_numpy(orient), torch.from_numpy(transl), shape_index=index).numpy()
    np.testing.assert_allclose(got, reference, atol=5e-5)  # metres


def test_keypoint_offsets_ride_rigidly_on_their_bones(body, keypoint_model, rng):
    """An offset keypoint is the plain one moved by its offset: at rest by the offset itself (in
    camera axes), in any pose by a vector of the same length (it turns with its bone), in the
    pruned chain as in the full one; keypoints without an offset do not move."""
    from anthrotap.body import ANNY_TO_CAMERA
    from anthrotap.mesh.fit import POSE_STD

    offsets = {"left_hip": (0.01, -0.02, 0.03), "nose": (0.0, 0.015, 0.0)}
    moved = KeypointModel(body, offsets=offsets)
    k = [FIT_NAMES.index(n) for n in offsets]
    others = [i for i in range(len(FIT_NAMES)) if i not in k]
    o = np.array(list(offsets.values()), np.float32)
    phen = torch.from_numpy(rng.uniform(0.1, 0.9, (3, 6)).astype(np.float32))

    def both(model_a, model_b, pose, orient, transl=None):
        out = []
        for m in (model_a, model_b):
            c, r = m.shape_coefficients(phen)
            out.append(m.keypoints(pose, c, r, orient, transl).numpy())
        return out

    pose = torch.from_numpy((rng.normal(size=(3, body.n_bones, 3)) * 0.5).astype(np.float32))
    orient = torch.from_numpy(rng.normal(size=(3, 3)).astype(np.float32))
    plain, shifted = both(keypoint_model, moved, pose, orient)
    np.testing.assert_array_equal(shifted[:, others], plain[:, others])
    # the offset turned by its bone's skinning rotation (Anny's own bone transforms), then to camera axes
    _, rest = keypoint_model.shape_coefficients(phen)
    transforms = keypoint_model.bone_transforms(pose, rest).numpy()  # (3, J, 4, 4)
    bone = KeypointModel.offset_bones(body).numpy()[k]
    R = np.stack([cv2_rodrigues(v) for v in orient.numpy()])
    expected = np.einsum("bkij,kj->bki", transforms[:, bone, :3, :3], o) @ np.asarray(ANNY_TO_CAMERA).T
    expected = np.einsum("bij,bkj->bki", R, expected)
    np.testing.assert_allclose(shifted[:, k] - plain[:, k], expected, atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(shifted[:, k] - plain[:, k], axis=-1),
                               np.broadcast_to(np.linalg.norm(o, axis=-1), (3, 2)), atol=2e-6)  # rigid
    bones = [body.bone_index(b) for b in POSE_STD]
    sub = pose[:, bones]
    rest_pose = torch.zeros_like(pose)
    rest_pose[:, bones] = sub
    c, r = moved.shape_coefficients(phen)
    full = moved.keypoints(rest_pose, c, r, orient).numpy()
    pruned = KeypointModel(body, active_bones=bones, offsets=offsets)
    c, r = pruned.shape_coefficients(phen)
    np.testing.assert_allclose(pruned.keypoints(sub, c, r, orient).numpy(), full, atol=5e-6)
    with pytest.raises(ValueError, match="no keypoint named"):
        KeypointModel(body, offsets={"tail": (0, 0, 0)})
    with pytest.raises(ValueError, match="no BlazePose offset for"):
        FitConfig(keypoint_offsets=["left_hip", "tail"])


def cv2_rodrigues(rotvec):
    import cv2

    return cv2.Rodrigues(np.asarray(rotvec, np.float64))[0]


def test_measured_offsets_are_mirror_images_and_small():
    """The shipped BlazePose offsets (bench/keypoint_offsets.py) tie left to right and stay within
    a few centimetres."""
    for name, (x, y, z) in BLAZEPOSE_OFFSETS_M.items():
        assert max(abs(x), abs(y), abs(z)) < 0.08, name
        twin = name.replace("left", "#").replace("right", "left").replace("#", "right")
        if twin != name:
            assert BLAZEPOSE_OFFSETS_M[twin] == pytest.approx((-x, y, z), abs=1e-4), name


def test_rest_pose_faces_the_camera_with_coco_sides(body, keypoint_model):
    kp = keypoint_model.from_vertices(body.rest_vertices[None])[0]
    names = keypoint_model.names
    assert kp[names.index("left_shoulder"), 0] > 0 > kp[names.index("right_shoulder"), 0]  # person's left = image right
    assert kp[names.index("nose"), 2] < kp[names.index("left_ear"), 2]  # nose nearer the camera
    assert kp[names.index("nose"), 1] < kp[names.index("left_ankle"), 1]  # y down


@pytest.fixture(scope="module", params=[False, True], ids=["regressor", "blazepose-offsets"])
def exact_fit(request, body, keypoint_model):
    """The fit on exact keypoints: Anny's regressor's (the default fit), or the regressor's moved by
    the BlazePose offsets (fitted with those offsets)."""
    scene = generate_scene(SceneConfig(n_people=2, n_frames=16, seed=2), body)
    P, T = scene.vertices.shape[:2]
    if request.param:
        model = KeypointModel(body, offsets=BLAZEPOSE_OFFSETS_M)
        c, r = model.shape_coefficients(torch.from_numpy(scene.phenotype))
        k3 = np.stack([model.keypoints(torch.from_numpy(scene.body_pose[p]), c[p:p + 1], r[p:p + 1],
                                       torch.from_numpy(scene.global_orient[p]), torch.from_numpy(scene.transl[p])).numpy()
                       for p in range(P)])
    else:
        k3 = np.stack([keypoint_model.from_vertices(scene.vertices[p]) for p in range(P)])
    k2, _ = project(k3, scene.intrinsics)
    world = k3 - k3[:, :, [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]].mean(2, keepdims=True)
    conf = np.ones(k2.shape[:3], np.float32)
    observed = np.ones((P, T), bool)
    observed[0, 6:9] = False  # a gap: only smoothness fills it
    k2[0, 6:9] = np.nan
    conf[1, 12] = 0.0  # a frame with no confident keypoint is flagged
    fit = fit_people(k2, conf, world, observed, np.ones((P, T), bool), scene.intrinsics, body,
                     FitConfig(keypoint_offsets=tuple(BLAZEPOSE_OFFSETS_M) if request.param else ()))
    return scene, fit, observed


def test_fit_to_exact_keypoints_recovers_the_meshes(body, exact_fit):
    scene, fit, observed = exact_fit
    errors = []
    for p in range(scene.vertices.shape[0]):
        ts = np.flatnonzero(observed[p] & fit.fitted[p])
        verts = body.posed_vertices(fit.body_pose[p, ts], fit.phenotype[p:p + 1], fit.global_orient[p, ts],
                                    fit.transl[p, ts])
        e = np.linalg.norm(project(verts, scene.intrinsics)[0] - project(scene.vertices[p, ts], scene.intrinsics)[0], axis=-1)
        errors.append(np.median(e) * 256 / max(scene.intrinsics.width, scene.intrinsics.height))
    assert max(errors) < 1.5, errors  # px at the 256 scale
    assert np.nanmedian(fit.residual_px) < 3.0


def test_fit_to_2d_keypoints_alone_recovers_the_meshes(body, keypoint_model):
    """A detector with 2D keypoints only (MoveNet's 17 COCO keypoints, no world landmarks): the fit
    starts from the upright rest pose, turned as the 2D shoulders say, and still lands on the
    bodies in the image."""
    scene = generate_scene(SceneConfig(n_people=2, n_frames=16, seed=3), body)
    P, T = scene.vertices.shape[:2]
    k3 = np.stack([keypoint_model.from_vertices(scene.vertices[p]) for p in range(P)])
    k2, _ = project(k3, scene.intrinsics)
    conf = np.ones(k2.shape[:3], np.float32)
    k2[..., 17:, :], conf[..., 17:] = np.nan, 0.0  # the COCO 17 only: no heels or toes
    world = np.full(k3.shape, np.nan, np.float32)
    fit = fit_people(k2, conf, world, np.ones((P, T), bool), np.ones((P, T), bool), scene.intrinsics, body)
    assert fit.fitted.all()
    for p in range(P):
        verts = body.posed_vertices(fit.body_pose[p], fit.phenotype[p:p + 1], fit.global_orient[p], fit.transl[p])
        e = np.linalg.norm(project(verts, scene.intrinsics)[0] - project(scene.vertices[p], scene.intrinsics)[0], axis=-1)
        assert np.median(e) * 256 / max(scene.intrinsics.width, scene.intrinsics.height) < 2.0  # px at the 256 scale


def test_shape_is_one_per_track_and_gaps_and_bad_frames_are_reported(exact_fit):
    scene, fit, observed = exact_fit
    assert fit.phenotype.shape == (2, 6) and ((fit.phenotype > 0) & (fit.phenotype < 1)).all()
    assert fit.flagged[1, 12] and not fit.fitted[1, 12]
    assert fit.fitted[0, 6:9].all() and np.isnan(fit.residual_px[0, 6:9]).all()  # gap filled, no residual
    # the filled gap lies between its neighbours
    z = fit.transl[0, 5:10, 2]
    assert min(z[0], z[-1]) - 0.2 < z[2] < max(z[0], z[-1]) + 0.2


def _rendered_silhouettes(scene, side=64, scale=1.3):
    """Silhouettes of the scene's people drawn from their projected triangles (the truth)."""
    import cv2

    from anthrotap.mesh.silhouette import Silhouettes

    P, T = scene.vertices.shape[:2]
    W, H = scene.intrinsics.width, scene.intrinsics.height
    out = Silhouettes(np.zeros((P, T, side, side), np.float32), np.full((P, T, 4), np.nan, np.float32),
                      np.zeros((P, T), bool))
    for p in range(P):
        for t in range(T):
            xy, _ = project(scene.vertices[p, t], scene.intrinsics)
            x0, y0 = xy.min(0)
            x1, y1 = xy.max(0)
            size = max(x1 - x0, y1 - y0) * scale
            left, top = (x0 + x1 - size) / 2, (y0 + y1 - size) / 2
            local = (xy - [left, top] + 0.5) / size * side * 8  # 8x supersampled mask of the crop square
            big = np.zeros((side * 8, side * 8), np.uint8)
            cv2.fillPoly(big, np.round(local[scene.faces]).astype(np.int32), 1)
            out.mask[p, t] = cv2.resize(big.astype(np.float32), (side, side), interpolation=cv2.INTER_AREA)
            out.box[p, t] = (left, top, left + size, top + size)
            out.ok[p, t] = True
    return out


def test_silhouettes_pull_a_too_narrow_fit_back_onto_the_body(body, keypoint_model):
    """Keypoints pulled 25% towards the body's midline (a body fitted to them is too narrow) plus
    2 px of noise, world landmarks likewise narrowed: with the true silhouettes (drawn from the
    scene's triangles) the vertex error drops."""
    from anthrotap.mesh.silhouette import SilhouetteConfig

    scene = generate_scene(SceneConfig(n_people=1, n_frames=12, width=320, height=180, seed=4), body)
    k3 = keypoint_model.from_vertices(scene.vertices[0])[None]
    k2, _ = project(k3, scene.intrinsics)
    centre = k2.mean(2, keepdims=True)
    k2 = centre + (k2 - centre) * np.array([0.75, 1.0], np.float32)
    rng = np.random.default_rng(0)
    k2 = k2 + rng.normal(0, 2.0, k2.shape).astype(np.float32)
    world = k3 - k3[:, :, [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]].mean(2, keepdims=True)
    world = world + rng.normal(0, 0.03, world.shape).astype(np.float32)
    world[..., 0] *= 0.75
    conf = np.ones(k2.shape[:3], np.float32)
    ones = np.ones((1, 12), bool)
    sil = _rendered_silhouettes(scene)

    def vertex_error(silhouettes):
        fit = fit_people(k2, conf, world, ones, ones, scene.intrinsics, body, FitConfig(), silhouettes,
                         SilhouetteConfig(weight=5.0))
        verts = body.posed_vertices(fit.body_pose[0], fit.phenotype[:1], fit.global_orient[0], fit.transl[0])
        e = np.linalg.norm(project(verts, scene.intrinsics)[0] - project(scene.vertices[0], scene.intrinsics)[0], axis=-1)
        return float(np.median(e))

    without, with_sil = vertex_error(None), vertex_error(sil)
    assert with_sil < 0.92 * without, (with_sil, without)  # measured: 2.46 vs 2.88 px


def test_empty_or_broken_silhouettes_do_not_break_the_fit(body, keypoint_model):
    """Regression: a mask flagged usable but empty gave an infinite distance map, NaN gradients
    and a segfault in grid_sample's backward (the annotate CLI on the real clip died)."""
    from anthrotap.mesh.silhouette import SilhouetteConfig

    scene = generate_scene(SceneConfig(n_people=1, n_frames=6, width=320, height=180, seed=4), body)
    k3 = keypoint_model.from_vertices(scene.vertices[0])[None]
    k2, _ = project(k3, scene.intrinsics)
    world = k3 - k3[:, :, [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]].mean(2, keepdims=True)
    sil = _rendered_silhouettes(scene)
    sil.mask[0, 1] = 0.0  # empty
    sil.box[0, 2] = np.nan  # no crop square
    ones = np.ones((1, 6), bool)
    fit = fit_people(k2, np.ones(k2.shape[:3], np.float32), world, ones, ones, scene.intrinsics, body,
                     FitConfig(), sil, SilhouetteConfig())
    assert np.isfinite(fit.body_pose).all() and np.isfinite(fit.transl).all() and fit.fitted.all()


def test_detection_masks_lie_on_the_rendered_body(body):
    """The masks the detection runs keep (full frame, tiles, crop re-runs; each maps its model
    input back to the frame its own way) cover the person's silhouette drawn from the scene's
    triangles, once mapped to frame pixels."""
    import cv2

    from anthrotap.mesh.detect import CropDetector, DetectionConfig, _tile_candidates, _tile_windows, detect_people
    from anthrotap.mesh.silhouette import mask_pool
    from anthrotap.synth import render_scene

    scene = generate_scene(SceneConfig(n_people=1, n_frames=6, seed=2), body)
    video = render_scene(scene, body.rest_vertices, style="person")
    truth = _rendered_silhouettes(scene)
    H, W = video.shape[1:3]

    def in_frame(square, mask):
        x0, y0, x1, _ = (float(v) for v in square)
        a = mask.shape[0] / (x1 - x0)  # frame px -> mask px
        M = np.array([[a, 0, (0.5 - x0) * a - 0.5], [0, a, (0.5 - y0) * a - 0.5]])
        return cv2.warpAffine(np.asarray(mask, np.float32), M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP) > 0.5

    def iou_with_truth(pool, t):
        found = pool.best(t, truth.box[0, t] * 1.0, 0.0)
        assert found is not None, t
        got, want = in_frame(*found), in_frame(truth.box[0, t], truth.mask[0, t])
        return (got & want).sum() / (got | want).sum()

    full = mask_pool()
    detect_people(video, scene.config.fps, DetectionConfig(tile_every=0), masks=full)
    crops = mask_pool()
    with CropDetector(video, DetectionConfig(), crops) as detector:
        for t in range(6):
            xy, _ = project(scene.vertices[0, t], scene.intrinsics)
            detector.detect(t, np.r_[xy.min(0), xy.max(0)])
    tiles = mask_pool()
    windows = [w for w in _tile_windows(H, W, 1)]
    found, entries = _tile_candidates(video, [0], windows, DetectionConfig(), masks=tiles)[0]
    assert len(entries) == len(found) and all(e is not None for e in entries)
    for entry in entries:
        tiles.add_entry(0, entry)
    scores = [iou_with_truth(full, t) for t in range(6)] + [iou_with_truth(crops, t) for t in range(6)] + \
        [iou_with_truth(tiles, 0)]
    assert min(scores) > 0.8, np.round(scores, 3)  # measured 0.92-0.95; a 10% scale error gives 0.14-0.18


def test_smoothing_follows_the_frame_rate():
    """``smoothing_fps`` (30 by default): both smoothing weights hold at that rate and scale with
    (fps / rate)^2 elsewhere (4x at 60 fps, 1/9 at Let's Dance's 10 fps); None gives every rate the
    same weights."""
    rated = FitConfig()
    assert rated.smoothing_fps == 30.0 and rated.at_rate(30.0) is rated
    for fps, factor in ((60.0, 4.0), (10.0, 1 / 9), (29.97, (29.97 / 30) ** 2)):
        at = rated.at_rate(fps)
        assert at.weight_smooth_pose == pytest.approx(200.0 * factor)
        assert at.weight_smooth_transl == pytest.approx(2.0 * factor)
        assert at.weight_3d == rated.weight_3d and at.iterations == rated.iterations  # nothing else moves
    plain = FitConfig(smoothing_fps=None)
    assert plain.at_rate(10.0) is plain and plain.at_rate(60.0) is plain
    with pytest.raises(ValueError):
        FitConfig(smoothing_fps=0)


def test_a_track_no_body_explains_is_told_apart_from_people(body, keypoint_model):
    """Two rendered people's exact keypoints and a third track with person 0's keypoints in the
    same places but under the wrong names (a fixed shuffle: a 'person' whose knees are where the
    shoulders are, as BlazePose's landmarks on a tree trunk or beside someone): the fit explains
    the people, not the third track, which ``unexplained_tracks`` names at the default threshold."""
    scene = generate_scene(SceneConfig(n_people=2, n_frames=12, seed=4), body)
    P, T = scene.vertices.shape[:2]
    k3 = np.stack([keypoint_model.from_vertices(scene.vertices[p]) for p in range(P)])
    shuffle = np.random.default_rng(3).permutation(len(FIT_NAMES))
    k3 = np.concatenate([k3, k3[:1, :, shuffle]])
    k2, _ = project(k3, scene.intrinsics)
    world = k3 - k3[:, :, [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]].mean(2, keepdims=True)
    conf = np.ones(k2.shape[:3], np.float32)
    observed = np.ones((P + 1, T), bool)
    fit = fit_people(k2, conf, world, observed, observed, scene.intrinsics, body)
    median = np.nanmedian(fit.relative_residual, 1)
    assert median[:2].max() < 0.02 and median[2] > 0.08, median  # measured 0.007, 0.009 and 0.25
    assert unexplained_tracks(fit, observed, FitConfig().max_track_residual).tolist() == [False, False, True]
    assert not unexplained_tracks(fit, observed, None).any()
    # only observed frames count: a track observed nowhere has no residual and is not named
    assert unexplained_tracks(fit, np.zeros_like(observed), 0.05).tolist() == [False, False, False]


def test_a_track_partly_unexplained_keeps_the_run_a_body_explains(body, keypoint_model):
    """A track whose first 14 frames hold landmarks under the wrong names (strewn over the person in
    front, as in the 30 fps crossing, seed 8) and, after a 3-frame gap, 13 frames of the person's
    exact keypoints: over the whole track the median residual is beyond the limit, so the whole-track
    rule drops it all; kept by runs, the person's 13 frames stay and the strewn ones go. A run
    shorter than ``min_run`` goes too."""
    scene = generate_scene(SceneConfig(n_people=1, n_frames=30, seed=4), body)
    T = scene.vertices.shape[1]
    k3 = keypoint_model.from_vertices(scene.vertices[0])[None]
    shuffle = np.random.default_rng(3).permutation(len(FIT_NAMES))
    k3[:, :14] = k3[:, :14, shuffle]
    k2, _ = project(k3, scene.intrinsics)
    world = k3 - k3[:, :, [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]].mean(2, keepdims=True)
    conf = np.ones(k2.shape[:3], np.float32)
    observed = np.ones((1, T), bool)
    observed[0, 14:17] = False  # the gap
    k2[0, 14:17], conf[0, 14:17] = np.nan, 0.0
    span = np.ones((1, T), bool)
    fit = fit_people(k2, conf, world, observed, span, scene.intrinsics, body)
    limit = FitConfig().max_track_residual
    assert unexplained_tracks(fit, observed, limit).tolist() == [True]
    assert not explained_frames(fit, observed, span, limit).any()  # the whole-track rule
    keep = explained_frames(fit, observed, span, limit, FitConfig().explained_run_frames)
    assert keep[0].tolist() == [False] * 17 + [True] * 13
    assert not explained_frames(fit, observed, span, limit, 14).any()  # 13 frames: too short a run
    # a track within the limit keeps its whole span, gaps included
    tail = dataclasses.replace(fit, relative_residual=fit.relative_residual[:, 17:])
    tail_obs = observed[:, 17:].copy()
    tail_obs[0, 5] = False  # a bridged frame inside
    assert explained_frames(tail, tail_obs, span[:, 17:], limit, 10).all()


def test_the_image_outweighs_world_landmarks_that_disagree(body, keypoint_model):
    """Exact 2D keypoints of a rendered person with world landmarks as far off as BlazePose's are on
    renders (hips within a few cm, limbs 8-38 cm off; here a median 14 cm: docs/mesh_recovery.md,
    '2026-12-22, world landmarks'): the fit at the default ``weight_3d`` lands on the body in the
    image, and closer than at the old weight 0.3, where the world landmarks pulled the limbs (and
    so the projected vertices) off."""
    scene = generate_scene(SceneConfig(n_people=1, n_frames=12, width=320, height=180, seed=4), body)
    k3 = keypoint_model.from_vertices(scene.vertices[0])[None]
    k2, _ = project(k3, scene.intrinsics)
    hips = [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]
    world = k3 - k3[:, :, hips].mean(2, keepdims=True)
    # off by a length that grows with the distance from the hips: 0.15 of it, per axis, per frame
    reach = np.linalg.norm(world, axis=-1, keepdims=True)
    world = world + np.random.default_rng(1).normal(0, 0.15, world.shape).astype(np.float32) * reach
    conf = np.ones(k2.shape[:3], np.float32)
    ones = np.ones((1, 12), bool)

    def vertex_error(config):
        fit = fit_people(k2, conf, world, ones, ones, scene.intrinsics, body, config)
        verts = body.posed_vertices(fit.body_pose[0], fit.phenotype[:1], fit.global_orient[0], fit.transl[0])
        e = np.linalg.norm(project(verts, scene.intrinsics)[0] - project(scene.vertices[0], scene.intrinsics)[0], axis=-1)
        return float(np.median(e)) * 256 / 320  # px at the 256 scale

    default, old = vertex_error(FitConfig()), vertex_error(FitConfig(weight_3d=0.3))
    assert default < 1.2 and default < 0.85 * old, (default, old)  # measured 0.71 against 0.91 px


def test_the_fit_repeats_exactly_on_several_threads(body):
    """Two fits of the same tracks give the same bits with torch on two threads (a main job run
    twice gave labels 0.1-0.4% apart: the gradient of the per-track shape, gathered to every frame
    by indexing, was summed back by index_put's parallel accumulate, in racing order)."""
    scene = generate_scene(SceneConfig(n_people=2, n_frames=60, seed=4), body)
    P, T = scene.vertices.shape[:2]
    model = KeypointModel(body)
    k3 = np.stack([model.from_vertices(scene.vertices[p]) for p in range(P)])
    k2, _ = project(k3, scene.intrinsics)
    world = k3 - k3[:, :, [FIT_NAMES.index("left_hip"), FIT_NAMES.index("right_hip")]].mean(2, keepdims=True)
    conf = np.ones(k2.shape[:3], np.float32)
    rows = np.ones((P, T), bool)
    rows[1, 40:] = False  # tracks of unequal length: the two threads' halves of the rows share a track
    config = FitConfig(iterations=30, start_iterations=5, shape_iterations=30)  # the shape's gradient every step
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        fits = [fit_people(k2, conf, world, rows, rows, scene.intrinsics, body, config) for _ in range(3)]
    finally:
        torch.set_num_threads(threads)
    for other in fits[1:]:
        for name in ("body_pose", "global_orient", "transl", "phenotype", "residual_px"):
            np.testing.assert_array_equal(getattr(other, name), getattr(fits[0], name), err_msg=name)
