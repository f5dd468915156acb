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


def test_tapvid_entry_normalised():
    tracks, vis = labels(T=4)
    video = np.zeros((4, 32, 48, 3), np.uint8)
    e = tapvid_entry(video, tracks, vis)
    assert e["points"].shape == (5, 4, 2) and e["occluded"].shape == (5, 4)
    np.testing.assert_allclose(e["points"][..., 0], (tracks[..., 0] + 0.5) / 48, rtol=1e-6)
    np.testing.assert_array_equal(e["occluded"], ~vis)


def test_export_writes_consistent_files(tmp_path):
    T, H, W = 10, 32, 48
    video = np.random.default_rng(1).integers(0, 255, (T, H, W, 3), dtype=np.uint8)
    tracks, vis = labels(N=6, T=T)
    vis[0] = False  # never visible: dropped (fewer than min_visible_frames)
    out = export_video_labels(tmp_path, "../evil/name", video, 10.0, tracks, vis, ExportConfig(tapvid_pickle=True))
    assert out["tracks_exported"] == 5
    for key in ("video", "labels", "overlay", "tapvid"):
        assert str(tmp_path) in out[key]
    rec = load_training_npy(out["labels"])
    decoded, _ = read_frames(tmp_path / rec["video_path"])
    assert rec["tracks"].shape[0] == decoded.shape[0] == T  # T matches the video it points to
    overlay, _ = read_frames(out["overlay"])
    assert overlay.shape == (T, H, W, 3)
    with open(out["tapvid"], "rb") as fh:
        entries = pickle.load(fh)
    assert list(entries) == ["evil_name"] and entries["evil_name"]["video"].shape == (T, H, W, 3)
    assert not list(tmp_path.rglob("*.partial*"))


@pytest.mark.parametrize("name, stem", [("a/b/../c", "a_b_.._c"), ("..", None), ("clip 01.mp4", "clip_01.mp4")])
def test_safe_name(name, stem):
    if stem is None:
        with pytest.raises(InputError):
            safe_name(name)
    else:
        assert safe_name(name) == stem and "/" not in safe_name(name)
