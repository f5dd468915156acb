import pickle

import numpy as np
import pytest

from anthrotap.errors import InputError
from anthrotap.export import (
    ExportConfig,
    export_video_labels,
    load_training_npy,
    safe_name,
    tapvid_entry,
    training_record,
)
from anthrotap.video import read_frames


def labels(N=5, T=8, seed=0):
    rng = np.random.default_rng(seed)
    tracks = rng.uniform(0, 30, (N, T, 2))
    vis = rng.uniform(size=(N, T)) > 0.3
    return tracks, vis


def test_training_record_is_frames_major_with_occlusion():
    tracks, vis = labels()
    tracks[1, 2] = np.nan
    rec = training_record(tracks, vis, (32, 48), "videos/a.mp4")
    assert rec["tracks"].shape == (8, 5, 2) and rec["tracks"].dtype == np.float32
    assert np.isfinite(rec["tracks"]).all()
    np.testing.assert_array_equal(rec["tracks"][:, 0], tracks[0].astype(np.float32))
    expected_occ = ~vis.T
    expected_occ[2, 1] = True  # no position: occluded
    np.testing.assert_array_equal(rec["occlusion"], expected_occ)
    np.testing.assert_array_equal(rec["tracks"][2, 1], tracks[1, 1].astype(np.float32))  # filled from neighbour
    assert rec["video_size"] == (32, 48) and rec["video_path"] == "videos/a.mp4"


def test_tapvid_entry_pinned_values():
    """TAP-Vid DAVIS stores points in [0, 1] with the image edges at 0 and 1 (its readers scale by
    (W, H)); our tracks have pixel centres at integers. Values by hand for a 4 x 2 image."""
    video = np.zeros((2, 2, 4, 3), np.uint8)  # T=2, H=2, W=4
    tracks = np.array([[[0.0, 0.0], [3.0, 1.0]],  # the first pixel's centre, then the last pixel's
                       [[-0.5, -0.5], [np.nan, np.nan]]])  # the top-left corner, then unlabelled
    vis = np.array([[True, True], [True, False]])
    e = tapvid_entry(video, tracks, vis)
    np.testing.assert_allclose(e["points"], [[[0.125, 0.25], [0.875, 0.75]], [[0.0, 0.0], [0.0, 0.0]]], atol=1e-7)
    np.testing.assert_array_equal(e["occluded"], [[False, False], [False, True]])
    assert e["points"].dtype == np.float32 and e["occluded"].dtype == bool and e["video"].dtype == np.uint8


def test_export_writes_consistent_files(tmp_path):
    T, H, W = 10, 32, 48
    video = np.random.default_rng(1).integers(0, 255, (T, H, W, 3), dtype=np.uint8)
    tracks, vis = labels(N=6, T=T)
    vis[0] = False  # never visible: dropped (fewer than min_visible_frames)
    out = export_video_labels(tmp_path, "../evil/name", video, 10.0, tracks, vis,
                              ExportConfig(tapvid_pickle=True, min_training_frames=T), person=np.arange(6) // 3,
                              vertex=np.arange(6) * 10, body_model="anny")
    assert out["tracks_exported"] == 5
    for key in ("video", "labels", "overlay", "tapvid"):
        assert str(tmp_path) in out[key]
    rec = load_training_npy(out["labels"])
    np.testing.assert_array_equal(rec["person"], [0, 0, 1, 1, 1])
    np.testing.assert_array_equal(rec["vertex"], [10, 20, 30, 40, 50])
    assert rec["body_model"] == "anny"
    decoded, _ = read_frames(tmp_path / rec["video_path"])
    assert rec["tracks"].shape[0] == decoded.shape[0] == T  # T matches the video it points to
    overlay, _ = read_frames(out["overlay"])
    assert overlay.shape == (T, H, W, 3)
    with open(out["tapvid"], "rb") as fh:
        entries = pickle.load(fh)
    assert list(entries) == ["evil_name"] and entries["evil_name"]["video"].shape == (T, H, W, 3)
    assert not list(tmp_path.rglob("*.partial*"))


def test_label_record_keeps_the_loader_contract():
    """The AnthroTAP loader (locotrack_pytorch/data/human_data.py) reads tracks, occlusion,
    video_size and video_path by name; the per-track extras are additional keys of the same dict."""
    tracks, vis = labels(N=3, T=6)
    rec = training_record(tracks, vis, (32, 48), "videos/a.mp4", person=[0, 0, 1], vertex=[5, 6, 7],
                          body_model="anny")
    assert {"tracks", "occlusion", "video_size", "video_path"} <= set(rec)
    assert set(rec) - {"tracks", "occlusion", "video_size", "video_path"} == {"person", "vertex", "body_model"}
    T, N, _ = rec["tracks"].shape
    assert rec["occlusion"].shape == (T, N) and rec["person"].shape == rec["vertex"].shape == (N,)
    with pytest.raises(ValueError, match="person"):
        training_record(tracks, vis, (32, 48), "v.mp4", person=[0, 1])


def test_a_video_shorter_than_the_minimum_gets_no_label_file(tmp_path):
    T = 10
    video = np.zeros((T, 8, 8, 3), np.uint8)
    tracks, vis = labels(N=2, T=T)
    stale = tmp_path / "labels" / "v.npy"
    stale.parent.mkdir()
    stale.write_bytes(b"an older run's labels")
    out = export_video_labels(tmp_path, "v", video, 10.0, tracks, vis, ExportConfig(min_training_frames=11))
    assert "labels" not in out and not stale.exists() and "video" in out
    out = export_video_labels(tmp_path, "v", video, 10.0, tracks, vis, ExportConfig(min_training_frames=10))
    assert load_training_npy(out["labels"])["tracks"].shape[0] == T


@pytest.mark.parametrize("name, stem", [("a/b/../c", "a_b_.._c"), ("..", None), ("clip 01.mp4", "clip_01.mp4")])
def test_safe_name(name, stem):
    if stem is None:
        with pytest.raises(InputError):
            safe_name(name)
    else:
        assert safe_name(name) == stem and "/" not in safe_name(name)


def test_overlay_dots_rings_and_trails_land_where_the_tracks_are():
    from anthrotap.export import draw_overlay

    frame = np.zeros((60, 80, 3), np.uint8)  # radius max(1, round(80 / 320)) = 1
    tracks = np.full((3, 3, 2), np.nan)
    tracks[0] = [[10, 10], [20, 10], [30, 10]]  # visible throughout: a trail and a dot at (30, 10)
    tracks[1, 2] = [50, 40]  # occluded at t=2: a ring, centre untouched
    tracks[2, 2] = [79, 59]  # in the corner: the dot is clipped to the image
    visible = np.array([[True, True, True], [False, False, False], [True, True, True]])
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    out = draw_overlay(frame, tracks, visible, 2, colours, trail=8)
    assert (out[10, 30] == [255, 0, 0]).all() and (out[10, 31] == [255, 0, 0]).all()  # dot (radius 1)
    assert out[10, 25, 0] > 0 and out[10, 15, 0] > 0 and out[40, 15].sum() == 0  # the trail, nothing else
    assert out[40, 50].sum() == 0 and (out[40, 51] == [0, 255, 0]).all() and (out[39, 50] == [0, 255, 0]).all()
    assert (out[59, 79] == [0, 0, 255]).all() and (out[58, 79] == [0, 0, 255]).all()
    assert frame.sum() == 0  # the input frame is not drawn on


def test_an_encoder_failure_leaves_no_overlay_file(tmp_path):
    from anthrotap.export import write_overlay_video

    frames = np.zeros((4, 32, 48, 3), np.uint8)
    tracks, vis = labels(N=5, T=4)
    path = write_overlay_video(tmp_path / "ok.mp4", frames, tracks, vis, 10.0)
    assert read_frames(path)[0].shape == (4, 32, 48, 3)

    def frames_that_fail():
        yield frames[0]
        raise RuntimeError("decode failed")

    from anthrotap.export import _write_frames

    with pytest.raises(RuntimeError, match="decode failed"):
        _write_frames(tmp_path / "bad.mp4", frames_that_fail(), (48, 32), 10.0)
    assert not (tmp_path / "bad.mp4").exists() and not list(tmp_path.glob("*bad*"))


def test_overlay_painter_bgr_is_the_rgb_drawing_channel_swapped():
    from anthrotap.export import OverlayPainter, _colours

    rng = np.random.default_rng(3)
    tracks = np.cumsum(rng.normal(0, 3, (40, 12, 2)), 1) + rng.uniform(0, 60, (40, 1, 2))
    tracks[rng.random((40, 12)) < 0.1] = np.nan
    visible = rng.random((40, 12)) < 0.7
    frame = rng.integers(0, 255, (64, 72, 3), dtype=np.uint8)
    painter = OverlayPainter(tracks, visible, _colours(24)[np.arange(40) % 24])
    for t in (0, 5, 11):
        rgb = painter.paint(frame, t)
        assert np.array_equal(painter.paint(frame, t, bgr=True), rgb[..., ::-1])
        assert (rgb != frame).any()


def test_frames_read_ahead_arrive_in_order_and_a_read_error_surfaces_at_its_frame():
    from anthrotap.export import _read_ahead

    class Frames:
        def __len__(self):
            return 30

        def __getitem__(self, t):
            if t == 17:
                raise OSError("chunk 17 unreadable")
            return np.full((2, 2, 3), t, np.uint8)

    got = []
    with pytest.raises(OSError, match="chunk 17"):
        for frame in _read_ahead(Frames(), depth=4):
            got.append(int(frame[0, 0, 0]))
    assert got == list(range(17))
    assert [int(f[0, 0, 0]) for f in _read_ahead(np.arange(5, dtype=np.uint8).reshape(5, 1, 1, 1) * np.ones((1, 2, 2, 3), np.uint8))] == [0, 1, 2, 3, 4]


def _mesh_points_reference(frame, points, person, colours, alpha=0.5):
    """draw_mesh_points written out over the whole frame, pixel by pixel (the referee)."""
    H, W = frame.shape[:2]
    layer = frame.astype(np.int64)
    drawn = np.zeros((H, W), bool)
    for (x, y), p in zip(points, person):
        if np.isfinite(x) and np.isfinite(y):
            c, r = int(np.round(x)), int(np.round(y))
            if 0 <= c < W and 0 <= r < H:
                layer[r, c] = colours[p]
                drawn[r, c] = True
    out = frame.copy()
    for r in range(H):
        for c in range(W):
            block = [(rr, cc) for rr in (r - 1, r) for cc in (c - 1, c) if rr >= 0 and cc >= 0]
            if any(drawn[rr, cc] for rr, cc in block):
                top = np.max([layer[rr, cc] for rr, cc in block], axis=0)
                out[r, c] = (alpha * top + (1 - alpha) * frame[r, c]).astype(np.uint8)
    return out


def test_mesh_points_blend_matches_the_whole_frame_dilation():
    """The mesh overlay works on the box around the points only: the pixels are those of the
    2x2 dilation over the whole frame, points at the frame's edges, outside it and NaN included."""
    from anthrotap.export import draw_mesh_points

    rng = np.random.default_rng(4)
    frame = rng.integers(0, 255, (31, 45, 3), dtype=np.uint8)
    colours = np.array([[255, 40, 0], [10, 200, 250]], np.uint8)
    points = np.concatenate([rng.uniform([10, 8], [30, 20], (25, 2)),
                             [[0, 0], [44, 30], [44.4, 12], [0.2, 30.4], [-3, 5], [46, 2], [np.nan, 4], [20, 31.6]]])
    person = rng.integers(0, 2, len(points))
    np.testing.assert_array_equal(draw_mesh_points(frame, points, person, colours),
                                  _mesh_points_reference(frame, points, person, colours))
    one = np.array([[12.0, 9.0], [13.0, 9.0]])  # a box away from every edge
    np.testing.assert_array_equal(draw_mesh_points(frame, one, [1, 1], colours, alpha=0.3),
                                  _mesh_points_reference(frame, one, [1, 1], colours, alpha=0.3))
    np.testing.assert_array_equal(draw_mesh_points(frame, np.full((3, 2), np.nan), [0, 0, 0], colours), frame)
