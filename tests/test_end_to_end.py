"""End to end on a tiny rendered scene: oracle meshes with injected errors -> labels."""

import json
import subprocess
import sys

import numpy as np
import pytest

from anthrotap.export import load_training_npy
from anthrotap.flow import compute_flows
from anthrotap.pipeline import TrackConfig, annotate_meshes, sample_track_vertices
from anthrotap.synth import OracleConfig, SceneConfig, generate_scene, oracle_meshes, render_scene
from anthrotap.synth.evaluate import ground_truth_tracks, label_quality
from anthrotap.video import read_frames

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quality(body):
    config = SceneConfig(n_people=2, n_frames=24, width=320, height=180, n_occluders=1, seed=21)
    scene = generate_scene(config, body)
    frames = render_scene(scene, body.rest_vertices)
    meshes = oracle_meshes(scene, body, OracleConfig(burst_rate=12.0, seed=4))
    ids = sample_track_vertices(body.rest_vertices, TrackConfig(vertices_per_person=150))
    annotation = annotate_meshes(meshes.vertices, meshes.tracked, scene.faces, scene.intrinsics, ids,
                                 flows=compute_flows(frames))
    return label_quality(annotation, ground_truth_tracks(scene, ids), (180, 320))


def test_visibility_matches_ground_truth(quality):
    assert quality["before"]["visibility_accuracy"] > 0.85


def test_filtering_removes_injected_errors(quality):
    assert quality["erroneous_transitions"] > 100  # the scene does contain errors
    assert quality["erroneous_removed"] > 0.85
    assert quality["after"]["erroneous_share"] < quality["before"]["erroneous_share"] / 3


def test_filtering_keeps_most_good_transitions(quality):
    assert quality["good_kept"] > 0.5
    assert quality["after"]["delta_avg"] > quality["before"]["delta_avg"]


def test_demo_command_writes_outputs(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "anthrotap.cli", "demo", "--out", str(out), "--frames", "10"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads((out / "summary" / "synthetic_demo.json").read_text())
    rec = load_training_npy(summary["outputs"]["labels"])
    video, _ = read_frames(out / rec["video_path"])
    assert rec["tracks"].shape[0] == video.shape[0] == 10
    assert np.isfinite(rec["tracks"]).all() and rec["occlusion"].dtype == bool
    assert (out / "tapvid" / "synthetic_demo.pkl").stat().st_size > 0
    assert read_frames(summary["outputs"]["overlay"])[0].shape[0] == 10
    assert "erroneous transitions removed" in proc.stdout
