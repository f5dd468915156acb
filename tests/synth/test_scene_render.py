import cv2
import numpy as np
import pytest

from anthrotap.camera import in_image, project
from anthrotap.synth import OracleConfig, SceneConfig, generate_scene, ground_truth_visibility, oracle_meshes, render_scene
from anthrotap.synth.scene import SyntheticScene


@pytest.fixture(scope="module")
def scene(body):
    return generate_scene(SceneConfig(n_people=2, n_frames=6, width=192, height=108, n_occluders=2, seed=6), body)


def test_scene_is_deterministic(body, scene):
    again = generate_scene(scene.config, body)
    np.testing.assert_array_equal(again.vertices, scene.vertices)
    other = generate_scene(scene.config.model_copy(update={"seed": 7}), body)
    assert not np.allclose(other.vertices, scene.vertices)


def test_people_in_front_of_camera_and_in_view(scene):
    assert (scene.vertices[..., 2] > 1.0).all()
    xy, _ = project(scene.vertices, scene.intrinsics)
    assert in_image(xy, scene.config.width, scene.config.height).mean() > 0.5


def test_render_matches_projection(body, scene):
    """Ray-cast visible vertices project onto the person's rendered silhouette."""
    frames = render_scene(scene, body.rest_vertices)
    assert frames.shape == (6, 108, 192, 3) and frames.dtype == np.uint8
    hidden = SyntheticScene(**{**scene.__dict__, "vertices": scene.vertices + np.float32([0, 0, 500])})
    empty = render_scene(hidden, body.rest_vertices)
    silhouette = np.abs(frames.astype(int) - empty.astype(int)).sum(-1) > 0
    silhouette = np.stack([cv2.dilate(s.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0 for s in silhouette])
    ids = np.arange(0, body.n_vertices, 7)
    vis = ground_truth_visibility(scene, ids)  # (P, T, Q)
    xy, _ = project(scene.vertices[:, :, ids], scene.intrinsics)
    inside = in_image(xy, 192, 108) & vis
    px = np.clip(np.round(xy).astype(int), 0, [191, 107])
    t_idx = np.broadcast_to(np.arange(6)[None, :, None], inside.shape)
    on_person = silhouette[t_idx, px[..., 1], px[..., 0]]
    assert on_person[inside].mean() > 0.99  # within one pixel of the rendered person


def test_occluders_hide_vertices(scene):
    ids = np.arange(0, scene.vertices.shape[2], 5)
    with_occ = ground_truth_visibility(scene, ids)
    without = ground_truth_visibility(scene, ids, with_occluders=False)
    assert (~with_occ & without).sum() > 20  # the occluder hides some vertices
    # occluders only ever hide; embree's float32 traversal may flip a ray through a shared edge
    assert (with_occ & ~without).mean() < 1e-4


def test_oracle_exact_and_corrupted(body, scene):
    exact = oracle_meshes(scene, body, OracleConfig.exact())
    np.testing.assert_allclose(exact.vertices, scene.vertices, atol=1e-5)
    assert exact.tracked.all() and not exact.burst.any()
    noisy = oracle_meshes(scene, body, OracleConfig(burst_rate=60.0, miss_rate=0.2, seed=1))
    assert noisy.burst.any() and not noisy.tracked.all()
    err = np.linalg.norm(noisy.vertices - scene.vertices, axis=-1).max(-1)  # (P, T) metres
    assert err[noisy.burst].mean() > 2 * err[~noisy.burst].mean()


def test_rendered_truth_agrees_with_ray_casting(scene):
    """The benchmarks' referee (depth and face-id buffers of the rasteriser) and the project's
    ray casting are independent implementations; they disagree only on silhouette vertices."""
    from anthrotap.synth.referee import rendered_truth

    ids = np.arange(0, scene.vertices.shape[2], 5)
    truth = rendered_truth(scene, ids)
    P, T = scene.vertices.shape[:2]
    per_track = lambda v: v.transpose(0, 2, 1).reshape(P * len(ids), T)
    ray = per_track(ground_truth_visibility(scene, ids)) & truth.in_view
    m = truth.in_view
    assert m.sum() > 5000 and 0.2 < truth.visible[m].mean() < 0.8
    assert (truth.visible == ray)[m].mean() > 0.95  # 192x108: silhouettes are a large share of vertices
    people_only = rendered_truth(scene, ids, with_occluders=False)
    assert (~truth.visible & people_only.visible).sum() > 20  # the occluders hide vertices here too
    # pinhole positions: the camera's own projection, written out independently
    xy, _ = project(scene.vertices[:, :, ids], scene.intrinsics)
    np.testing.assert_allclose(truth.tracks, np.moveaxis(xy, 2, 1).reshape(P * len(ids), T, 2), atol=1e-3)


def test_rendered_truth_hand_made_wall(body):
    """A person behind an opaque wall standing between them and the camera: nothing visible;
    move the wall behind them: the front of the body is visible, the back is not."""
    from anthrotap.synth.referee import rendered_truth
    from anthrotap.synth.scene import Mesh

    base = generate_scene(SceneConfig(n_people=1, n_frames=2, width=96, height=64, seed=3), body)
    z = float(base.vertices[0, 0, :, 2].mean())
    wall = lambda depth: Mesh(np.array([[-20, -20, depth], [20, -20, depth], [20, 20, depth], [-20, 20, depth]], float),
                              np.array([[0, 1, 2], [0, 2, 3]]))
    ids = np.arange(0, body.n_vertices, 11)
    blocked = SyntheticScene(**{**base.__dict__, "occluders": [wall(z - 1.0)]})
    assert rendered_truth(blocked, ids).in_view.any() and not rendered_truth(blocked, ids).visible.any()
    behind = SyntheticScene(**{**base.__dict__, "occluders": [wall(z + 2.0)]})
    vis = rendered_truth(behind, ids).visible[:, 0][rendered_truth(behind, ids).in_view[:, 0]]
    assert 0.25 < vis.mean() < 0.75  # about the half of the body facing the camera


def test_identity_figures_count_switches_fragments_and_recall(body):
    """The benchmark's identity figures on hand-made recoveries of a 2-person scene: the truth
    itself; the two people exchanged half-way (2 switches); one person split in two tracks
    (a fragment, no switch); one person missing in half the frames (recall 0.75)."""
    from anthrotap.mesh.keypoints import KeypointModel
    from anthrotap.synth.evaluate import identity_figures

    scene = generate_scene(SceneConfig(n_people=2, n_frames=8, width=192, height=108, seed=6,
                                       depth_range_m=(4.0, 4.5)), body)
    km = KeypointModel(body)
    V = scene.vertices
    T = V.shape[1]
    everyone = np.ones((2, T), bool)
    truth = identity_figures(V, everyone, scene, km.from_vertices)
    assert truth["meshed_share"] == 1.0 and truth["identity_switches"] == 0 and truth["tracks_per_person"] == [1, 1]
    assert truth["mirrored_share"] == 0.0 and truth["false_tracks"] == 0
    swapped = V.copy()
    swapped[0, 4:], swapped[1, 4:] = V[1, 4:], V[0, 4:]
    f = identity_figures(swapped, everyone, scene, km.from_vertices)
    assert f["identity_switches"] == 2 and f["track_changes"] == 2
    split = np.concatenate([V[:1], V[1:2], V[:1]])  # person 0 as tracks 0 and 2
    tracked = np.array([[True] * 4 + [False] * 4, [True] * 8, [False] * 4 + [True] * 4])
    f = identity_figures(np.where(tracked[..., None, None], split, np.nan), tracked, scene, km.from_vertices)
    assert f["identity_switches"] == 0 and f["track_changes"] == 1 and f["tracks_per_person"] == [2, 1]
    half = everyone.copy()
    half[1, ::2] = False
    f = identity_figures(np.where(half[..., None, None], V, np.nan), half, scene, km.from_vertices)
    assert f["meshed_share"] == 0.75
    # the same recovery counted only where a person shows enough of themselves: person 1 "hidden"
    # in its odd frames (the ones it is missing in) leaves every person-frame shown meshed
    shown = np.full((2, T), 0.5)
    shown[1, ::2] = 0.1
    f = identity_figures(np.where(half[..., None, None], V, np.nan), half, scene, km.from_vertices, visible_share=shown)
    assert f["person_frames_shown"] == 2 * T - T // 2 and f["meshed_share_shown"] == 1.0 and f["meshed_share"] == 0.75
    assert "meshed_share_shown" not in truth


def test_start_spread_lines_people_up(body):
    """start_spread: people start spread across the frame (a dance line-up) instead of bunched
    near the centre; the default keeps the scenes as they were."""
    bunched = generate_scene(SceneConfig(n_people=6, n_frames=2, seed=5, depth_range_m=(9.0, 16.0)), body)
    again = generate_scene(SceneConfig(n_people=6, n_frames=2, seed=5, depth_range_m=(9.0, 16.0), start_spread=0.3), body)
    spread = generate_scene(SceneConfig(n_people=6, n_frames=2, seed=5, depth_range_m=(9.0, 16.0), start_spread=0.9), body)
    np.testing.assert_array_equal(bunched.vertices, again.vertices)
    # horizontal image position of each person's root in the first frame
    u = lambda s: s.intrinsics.fx * s.transl[:, 0, 0] / s.transl[:, 0, 2] + s.intrinsics.cx
    assert np.ptp(u(spread)) > 1.8 * np.ptp(u(bunched))


def test_face_style_paints_the_head_only_and_its_front_unlike_its_back(body):
    """The "face" style differs from "person" only on the head, with hair at the back of it and
    eyes and a mouth at the front: a head seen from behind looks unlike one seen from the front."""
    from anthrotap.synth.render import face_paint

    scene = generate_scene(SceneConfig(n_people=1, n_frames=2, width=320, height=180, seed=2), body)
    plain = render_scene(scene, body.rest_vertices, style="person").astype(int)
    painted = render_scene(scene, body.rest_vertices, style="face").astype(int)
    changed = np.abs(painted - plain).sum(-1) > 30  # (T, H, W)
    paint = face_paint(body.rest_vertices)
    head = np.flatnonzero(paint[:, 3] > 0)
    xy, _ = project(scene.vertices[0][:, head], scene.intrinsics)  # (T, n, 2)
    for t in range(2):
        lo = np.floor(xy[t].min(0)).astype(int) - 2
        hi = np.ceil(xy[t].max(0)).astype(int) + 3
        near_head = np.zeros(changed[t].shape, bool)
        near_head[max(lo[1], 0):hi[1], max(lo[0], 0):hi[0]] = True
        assert changed[t].sum() >= 5
        assert not (changed[t] & ~near_head).any()
    # on the rest mesh (face towards -z): hair behind the ears, eyes and mouth in front of them
    z = body.rest_vertices[:, 2]
    dark = paint[:, 3] > 0
    hair = dark & (paint[:, 0] > 0.12) & (paint[:, 0] < 0.2)
    mouth = dark & (paint[:, 0] > 0.5)
    eyes = dark & (paint[:, 0] < 0.1)
    assert hair.sum() > 50 and (z[hair] > -0.1).mean() > 0.8
    assert eyes.sum() >= 4 and mouth.sum() >= 2
    assert (z[eyes] < -0.09).all() and (z[mouth] < -0.09).all()
