"""Calibration reading and triangulation used by the cross-view referee (bench/crossview.py)."""

import numpy as np
import pytest

from anthrotap.errors import InputError
from anthrotap.multiview import Camera, read_qualisys, triangulate

_QCA = """<?xml version='1.0' encoding='ASCII'?>
<calibration><cameras>
  <camera serial="camA" model="none">
    <fov_video bottom="479" left="0" right="639" top="0"/>
    <transform r11="1" r12="0" r13="0" r21="0" r22="1" r23="0" r31="0" r32="0" r33="1" x="0" y="0" z="3000"/>
    <intrinsic centerPointU="20480" centerPointV="15360" focalLengthU="32000" focalLengthV="32000"
      radialDistortion1="0" radialDistortion2="0" tangentalDistortion1="0" tangentalDistortion2="0"/>
  </camera>
</cameras></calibration>
"""


def test_qualisys_camera_converted_to_opencv(tmp_path):
    """A camera 3 m up the world z axis with identity Qualisys rotation looks down -z with y up;
    in OpenCV terms it looks along world -z: the world origin is 3 m in front, at the centre."""
    path = tmp_path / "c.qca.txt"
    path.write_text(_QCA)
    (cam,) = read_qualisys(path)
    assert cam.name == "camA" and cam.size_wh == (640, 480)
    np.testing.assert_allclose(cam.K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_allclose(cam.R @ np.zeros(3) + cam.t, [0, 0, 3])  # origin 3 m ahead
    # world +x stays image right; world +y (up in the Qualisys camera's view) is image up
    px = cam.project(np.array([[0.3, 0.0, 0.0], [0.0, 0.3, 0.0]]))
    np.testing.assert_allclose(px, [[370, 240], [320, 190]], atol=1e-9)
    with pytest.raises(InputError, match="not a readable Qualisys"):
        (tmp_path / "bad.qca.txt").write_text("<calibration")
        read_qualisys(tmp_path / "bad.qca.txt")


def _ring(n=4, radius=4.0):
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        centre = np.array([radius * np.cos(a), radius * np.sin(a), 1.5])
        forward = -centre / np.linalg.norm(centre)
        right = np.cross(forward, [0, 0, 1.0]); right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])
        K = np.array([[800, 0, 320], [0, 800, 240], [0, 0, 1.0]])
        cams.append(Camera(f"c{k}", K, np.array([-0.05, 0.01, 0.001, -0.001]), R, -R @ centre, (640, 480)))
    return cams


def test_triangulation_recovers_points_through_distortion():
    rng = np.random.default_rng(0)
    cams = _ring()
    X = rng.uniform(-0.5, 0.5, (50, 3)) + [0, 0, 1.0]
    pix = np.stack([c.project(X) for c in cams])
    valid = np.ones((4, 50), bool)
    valid[0, :10] = False  # seen by 3 views
    valid[1:3, 10:20] = False  # seen by 2
    valid[1:, 20:25] = False  # seen by 1: no point
    got = triangulate(cams, pix, valid)
    np.testing.assert_allclose(got[:20], X[:20], atol=1e-6)
    np.testing.assert_allclose(got[25:], X[25:], atol=1e-6)
    assert np.isnan(got[20:25]).all()
    # with 1 px of noise, the error is millimetres at 4 m
    noisy = pix + rng.normal(0, 1.0, pix.shape)
    err = np.linalg.norm(triangulate(cams, noisy, np.ones((4, 50), bool)) - X, axis=-1)
    assert np.median(err) < 0.005


def test_referee_seeds_prefer_the_subjects_whole_track_to_a_short_piece():
    """bench/crossview.py picks one track per view whose hip centres agree across views. A short
    piece of a split track (24 of 100 frames, here exact) agrees best over its few frames, also
    because the other views' triangulation then fits 3 views instead of 4; it must not win over the
    subject's whole track (it moved the referee's frame offsets on 2026-12-18)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("crossview", Path(__file__).resolve().parents[1] / "bench" / "crossview.py")
    crossview = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(crossview)  # the bench script, without putting bench/ on sys.path
    seed_candidates = crossview.seed_candidates

    from anthrotap.mesh.landmarks import FIT_NAMES

    rng = np.random.default_rng(3)
    cams, T, K = _ring(), 100, len(FIT_NAMES)
    s = np.linspace(0, 1, T)[:, None]
    hips = np.hstack([0.4 * np.sin(4 * s), 0.3 * np.cos(3 * s), 1.0 + 0.05 * s])  # (T, 3) the subject's hip centre
    views = {}
    for c, cam in enumerate(cams):
        whole = cam.project(hips) + rng.normal(0, 1.0, (T, 2))  # the subject's track, 1 px noise
        tracks = [whole]
        if c == 2:
            piece = np.full((T, 2), np.nan)
            piece[40:64] = cam.project(hips[40:64])
            tracks.append(piece)
        kp = np.repeat(np.stack(tracks)[:, :, None], K, axis=2)  # (P, T, K, 2): every keypoint at the hips
        views[f"v{c}_keypoints"] = kp
        views[f"v{c}_label"] = np.zeros((1, T), bool)
    best = seed_candidates(views, cams, [0] * 4, 2)
    assert best[0] == {0: [0], 1: [0], 2: [0], 3: [0]}, best
    assert best[1] == {0: [0], 1: [0], 2: [1], 3: [0]}  # the piece is still a candidate
