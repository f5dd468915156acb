"""The annotate flow on the real two-person clip, through the CLI (and a bad file beside it)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from anthrotap.export import load_training_npy

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(sample_video, tmp_path_factory):
    out = tmp_path_factory.mktemp("annotate")
    bad = out / "notes.mp4"
    bad.write_text("this is not a video")
    proc = subprocess.run([sys.executable, "-m", "anthrotap.cli", "annotate", str(bad), str(sample_video), "--out",
                           str(out), "--cache", str(out / "cache"), "--max-frames", "100", "--max-side", "480"],
                          capture_output=True, text=True)
    return out, proc


def test_bad_file_is_reported_and_the_video_still_annotated(run):
    out, proc = run
    assert proc.returncode == 1
    assert "notes.mp4" in proc.stderr and "FAILED" in proc.stderr
    assert (out / "labels" / "sports2d_demo.npy").is_file()


def test_labels_and_summary_of_the_real_clip(run):
    out, _ = run
    summary = json.loads((out / "summary.json").read_text())["videos"][0]
    assert summary["frames"] == 100 and summary["people"] >= 1 and summary["body_model"] == "anny"
    assert max(summary["frames_with_mesh_per_person"]) >= 30
    assert summary["fit_residual_px_median"] < 10
    record = load_training_npy(out / "labels" / "sports2d_demo.npy")
    T, N, _ = record["tracks"].shape
    assert T == 100 and N > 0 and np.isfinite(record["tracks"]).all()
    assert (~record["occlusion"]).sum() > 0
    assert (out / "meshes" / "sports2d_demo.mp4").stat().st_size > 0


def test_in_process_annotate_video_without_prefect(sample_video, tmp_path):
    from anthrotap.annotate import AnnotateConfig, annotate_video
    from anthrotap.video import DecodeConfig

    summary = annotate_video(sample_video, tmp_path, AnnotateConfig(decode=DecodeConfig(max_side=320, max_frames=40),
                                                                     export={"min_training_frames": 40}))
    assert summary["frames"] == 40 and summary["people"] >= 1 and summary["trainable"]
    record = load_training_npy(summary["outputs"]["labels"])
    assert record["tracks"].shape[0] == 40 and np.isfinite(record["tracks"]).all()
    assert json.loads((tmp_path / "summary" / "sports2d_demo.json").read_text())["name"] == "sports2d_demo"
