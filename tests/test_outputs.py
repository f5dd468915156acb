"""Every output file is what the run's cache entries say (real Prefect server, Zarr cache on disk,
the real 100-frame clip with ~200 exported tracks).

The expected labels are recomputed from the run's own projection and filtering entries, never
re-read from the file under test.
"""

import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from anthrotap.annotate import AnnotateConfig
from anthrotap.export import load_training_npy
from storage import StageCache

pytestmark = pytest.mark.slow


def _params(inputs, tmp_path, **config):
    from flows.annotate import AnnotateParameters

    from conftest import ORCHESTRATION_MESH

    return AnnotateParameters(inputs=[str(i) for i in inputs], output_root=str(tmp_path / "out"),
                              cache_root=str(tmp_path / "cache"),
                              config=AnnotateConfig(**{"mesh_recovery": ORCHESTRATION_MESH, **config}))


def assert_labels_match_entries(row: dict, cache_root, config: AnnotateConfig) -> dict:
    """The label file of a summary row equals the record its projection and filtering entries
    imply: the tracks with >= min_visible_frames labelled-visible frames, frames-major, True =
    occluded, with their person and vertex ids."""
    cache = StageCache(cache_root)
    p = cache.open("projection", row["keys"]["projection"], verify=True)
    f = cache.open("filtering", row["keys"]["filtering"], verify=True)
    tracks, label = p.array("tracks"), f.array("label_visible")
    chosen = label.sum(1) >= config.export.min_visible_frames
    record = load_training_npy(row["outputs"]["labels"])
    assert record["tracks"].shape == (row["frames"], int(chosen.sum()), 2)
    np.testing.assert_array_equal(record["occlusion"], ~label[chosen].T)
    vis = ~record["occlusion"]
    np.testing.assert_allclose(record["tracks"][vis], tracks[chosen].transpose(1, 0, 2)[vis], atol=1e-5)
    np.testing.assert_array_equal(record["person"], p.array("person")[chosen])
    np.testing.assert_array_equal(record["vertex"], p.array("vertex")[chosen])
    assert record["body_model"] == "anny"
    assert row["tracks_exported"] == int(chosen.sum()) and row["labelled_points"] == int(label[chosen].sum())
    return record


def test_settings_round_trip_leaves_the_labels_of_the_last_run(server, clip, tmp_path):
    """A, then B, then A again into one output folder: each run's files are its own (the third is
    an export cache hit whose files B had overwritten: they are checked and written again)."""
    from flows.annotate import annotate

    a = _params([clip], tmp_path)
    b = _params([clip], tmp_path, filtering={"tau_ratio": 0.0, "min_checked": 40})
    first = annotate(a)["videos"][0]
    rec_a = assert_labels_match_entries(first, a.cache_root, a.config)
    assert first["tracks_exported"] >= 100 and first["labelled_points"] >= 3000  # a clip with real labels
    second = annotate(b)["videos"][0]
    assert_labels_match_entries(second, b.cache_root, b.config)
    assert second["tracks_exported"] < first["tracks_exported"]
    third = annotate(a)["videos"][0]
    assert all(third["cache_hit"][s] for s in ("decode", "mesh_recovery", "filtering", "metrics"))
    rec = assert_labels_match_entries(third, a.cache_root, a.config)
    np.testing.assert_array_equal(rec["tracks"], rec_a["tracks"])
    assert third["tracks_exported"] == first["tracks_exported"]
    # the overlays and mesh video were checked too: a file edited behind the cache's back is rewritten
    overlay = third["outputs"]["overlay"]
    with open(overlay, "ab") as fh:
        fh.write(b"junk")
    fourth = annotate(a)["videos"][0]
    assert not fourth["cache_hit"]["export"]
    from tasks.stages import stale_outputs
    from tasks.refs import StageRef

    assert stale_outputs(a.cache_root, StageRef(stage="export", key=fourth["keys"]["export"], hit=True,
                                                seconds=0)) == []
    assert (tmp_path / "out" / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_same_bytes_under_another_name_get_their_own_files(server, clip, tmp_path):
    from flows.annotate import annotate

    copy = tmp_path / "copy_of_clip.mp4"
    shutil.copy(clip, copy)
    params = _params([clip], tmp_path)
    annotate(params)
    summary = annotate(params.model_copy(update={"inputs": [str(copy)]}))
    row = summary["videos"][0]
    assert all(row["cache_hit"][s] for s in ("decode", "mesh_recovery", "flow", "filtering", "metrics"))
    assert row["outputs"]["labels"].endswith("labels/copy_of_clip.npy")
    assert row["outputs"]["video"].endswith("videos/copy_of_clip.mp4")
    record = assert_labels_match_entries(row, params.cache_root, params.config)
    assert record["video_path"] == "videos/copy_of_clip.mp4"
    assert (tmp_path / "out" / "labels" / "clip.npy").is_file()


def test_force_replaces_a_stale_entry(server, clip, tmp_path):
    """An entry left by older code under the same key is what --force exists for: it must be
    recomputed and replace the stale one, and everything written from it follows."""
    from flows.annotate import annotate

    params = _params([clip], tmp_path)
    row = annotate(params)["videos"][0]
    cache = StageCache(params.cache_root)
    key = row["keys"]["filtering"]
    good = cache.open("filtering", key).arrays()
    stale = {k: np.zeros_like(v) for k, v in good.items()}  # e.g. a filter bug: nothing labelled
    cache.put("filtering", key, stale, {}, replace=True)
    for stage in ("metrics", "export"):  # and what was computed from it
        cache.delete(stage, row["keys"][stage])
    hit = annotate(params)["videos"][0]
    assert hit["cache_hit"]["filtering"] and hit["tracks_exported"] == 0  # the cache trusts its entry
    forced = annotate(params.model_copy(update={"force": ["filtering"]}))["videos"][0]
    assert not any(forced["cache_hit"][s] for s in ("filtering", "metrics", "export"))  # downstream follows
    assert forced["cache_hit"]["visibility"]
    np.testing.assert_array_equal(cache.open("filtering", key).array("label_visible"), good["label_visible"])
    assert forced["tracks_exported"] == row["tracks_exported"]
    assert_labels_match_entries(forced, params.cache_root, params.config)


def test_a_short_video_is_reported_not_trainable(server, short_clip, tmp_path):
    from flows.annotate import annotate
    from flows.report import video_row

    summary = annotate(_params([short_clip], tmp_path))
    row = summary["videos"][0]
    assert row["trainable"] is False and "24 frames < min_training_frames 95" in row["not_trainable_reason"]
    assert "labels" not in row["outputs"] and not (tmp_path / "out" / "labels" / "short.npy").exists()
    assert summary["not_trainable"] == [{"name": "short", "reason": row["not_trainable_reason"]}]
    assert video_row(row)["trainable"].startswith("no: 24 frames")
    lowered = annotate(_params([short_clip], tmp_path, export={"min_training_frames": 20}))["videos"][0]
    assert lowered["trainable"] and lowered["cache_hit"]["filtering"] and not lowered["cache_hit"]["metrics"]
    assert load_training_npy(lowered["outputs"]["labels"])["tracks"].shape[0] == 24


def test_cli_tapvid_writes_clip_and_dataset_pickles(server, clip, tmp_path):
    import os

    out, cache = tmp_path / "out", tmp_path / "cache"
    env = {**os.environ, "PREFECT_API_URL": server}
    run = subprocess.run([sys.executable, "-m", "anthrotap.cli", "annotate", str(clip), "--out", str(out), "--cache",
                          str(cache), "--tapvid"], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    with open(out / "tapvid_dataset.pkl", "rb") as fh:
        dataset = pickle.load(fh)  # a file this test's run just wrote
    assert list(dataset) == ["clip"]
    entry = dataset["clip"]
    record = load_training_npy(out / "labels" / "clip.npy")
    T, H, W = entry["video"].shape[:3]
    assert entry["video"].dtype == np.uint8 and (T, H, W) == (100, 180, 320)
    assert entry["points"].shape == (record["tracks"].shape[1], T, 2) and entry["occluded"].dtype == bool
    np.testing.assert_array_equal(entry["occluded"], record["occlusion"].T)
    # tapnet's DAVIS reader scales points by (W, H) to pixels with edges at 0: pixel centres at +0.5
    vis = ~entry["occluded"]
    np.testing.assert_allclose(entry["points"][vis] * [W, H] - 0.5, record["tracks"].transpose(1, 0, 2)[vis],
                               atol=1e-3)
    with open(out / "tapvid" / "clip.pkl", "rb") as fh:
        assert list(pickle.load(fh)) == ["clip"]


def test_a_mesh_overlay_that_cannot_be_written_fails_the_video_and_resumes(server, clip, tmp_path):
    """The mesh overlay is drawn in a thread beside the other files. When it cannot be written
    (here: ``meshes`` is a file), the video fails with that error, no export entry is
    committed and no drawing thread is left; once the folder can be made, a re-run writes
    every output from the cached stages."""
    import threading

    from flows.annotate import annotate

    params = _params([clip], tmp_path)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "meshes").write_text("not a folder")
    failed = annotate(params)
    assert failed["videos"] == [] and len(failed["failed"]) == 1
    assert "meshes" in failed["failed"][0]["error"], failed["failed"][0]["error"]
    assert not [t for t in threading.enumerate() if t.name.startswith("anthrotap-mesh-overlay") and t.is_alive()]
    assert not [r for r in StageCache(params.cache_root).entries() if r["stage"] == "export"]
    (tmp_path / "out" / "meshes").unlink()
    row = annotate(params)["videos"][0]
    assert row["cache_hit"]["filtering"] and not row["cache_hit"]["export"]
    for kind in ("video", "labels", "overlay", "mesh_overlay"):
        assert Path(row["outputs"][kind]).is_file(), kind
    assert_labels_match_entries(row, params.cache_root, params.config)
