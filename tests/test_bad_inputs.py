"""The bad-input corpus through the real flow (Prefect server, Zarr cache): every input gives a
clear error naming its file or a sound result, and the batch goes on; invalid settings name the
field; a Let's Dance root with unexpected files lists them and annotates the rest."""

import subprocess
import sys

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from anthrotap.export import load_training_npy, write_video
from anthrotap.sources import discover_letsdance
from anthrotap.video import DecodeConfig, read_frames

pytestmark = pytest.mark.slow


def _png_folder(folder, frames, gray=False):
    folder.mkdir()
    for t, frame in enumerate(frames):
        image = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if gray else cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        cv2.imwrite(str(folder / f"f{t}.png"), image)
    return folder


@pytest.fixture(scope="module")
def corpus(clip, tmp_path_factory):
    """name -> (path, expected): "error" (a clear failure naming the input) or "sound"."""
    root = tmp_path_factory.mktemp("corpus")
    frames, fps = read_frames(clip)
    H, W = frames.shape[1:3]
    items = {}

    def bad(name, path):
        items[name] = (path, "error")

    def sound(name, path):
        items[name] = (path, "sound")

    (root / "empty.mp4").write_bytes(b"")
    bad("empty", root / "empty.mp4")
    (root / "truncated.mp4").write_bytes(clip.read_bytes()[:3000])
    bad("truncated", root / "truncated.mp4")
    (root / "text.mp4").write_text("this is not a video\n" * 50)
    bad("text", root / "text.mp4")
    writer = cv2.VideoWriter(str(root / "zero_frames.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W, H))
    writer.release()
    bad("zero_frames", root / "zero_frames.mp4")
    mixed = _png_folder(root / "mixed_sizes", frames[:6])
    cv2.imwrite(str(mixed / "f3.png"), cv2.resize(frames[3], (W // 2, H // 2)))
    bad("mixed_sizes", mixed)
    broken = _png_folder(root / "broken_image", frames[:6])
    (broken / "f2.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    bad("broken_image", broken)

    sound("good", write_video(root / "good.mp4", frames, fps))
    sound("single_frame", write_video(root / "single_frame.mp4", frames[:1], fps))
    sound("tiny", write_video(root / "tiny.mp4", np.stack([cv2.resize(f, (16, 16)) for f in frames[:12]]), fps))
    sound("huge", write_video(root / "huge.mp4", np.stack([cv2.resize(f, (3840, 2160)) for f in frames[:3]]), fps))
    sound("grayscale", _png_folder(root / "grayscale", frames[:12], gray=True))
    sound("odd_size", _png_folder(root / "odd_size", [cv2.resize(f, (321, 179)) for f in frames[:12]]))
    sound("no_person", write_video(root / "no_person.mp4", np.full((12, H, W, 3), 90, np.uint8), fps))
    noise = np.random.default_rng(0).integers(0, 255, (12, H, W, 3), dtype=np.uint8)
    sound("noise", write_video(root / "noise.mp4", noise, fps))
    # people cut by the frame edge: the clip shifted left so the right half of the scene is gone
    sound("border", write_video(root / "border.mp4", np.ascontiguousarray(frames[:, :, W // 3: W // 3 + W // 2]), fps))
    return items


def test_every_bad_input_fails_clearly_and_the_batch_goes_on(server, corpus, tmp_path):
    from flows.annotate import AnnotateParameters, annotate

    params = AnnotateParameters(inputs=[str(p) for p, _ in corpus.values()], output_root=str(tmp_path / "out"),
                                cache_root=str(tmp_path / "cache"),
                                config={"export": {"min_training_frames": 0}})  # short clips: labels all the same
    summary = annotate(params)
    done = {v["name"]: v for v in summary["videos"]}
    failed = {f["name"]: f["error"] for f in summary["failed"]}
    for name, (path, expected) in corpus.items():
        if expected == "error":
            assert name in failed, f"{name} should fail"
            assert path.name in failed[name], failed[name]  # the error names the input
            continue
        assert name in done, f"{name}: {failed.get(name)}"
        video = done[name]
        record = load_training_npy(video["outputs"]["labels"])
        tracks, vis = record["tracks"], ~record["occlusion"]  # (T, N, 2), (T, N)
        assert np.isfinite(tracks).all()
        H, W = video["size_hw"]
        seen = tracks[vis]
        assert ((seen >= -0.5) & (seen <= np.array([W, H]) - 0.5)).all()  # visible labels lie in the image
    assert done["good"]["tracks_kept"] > 0
    for name in ("no_person", "noise", "tiny", "single_frame"):
        assert load_training_npy(done[name]["outputs"]["labels"])["tracks"].shape[1] == 0, name
    assert done["huge"]["size_hw"] == [360, 640]  # decoded at the default longest side, 640


def test_invalid_settings_name_the_field(clip, tmp_path):
    from flows.annotate import AnnotateParameters

    with pytest.raises(ValidationError, match=r"config\.filtering\.tau_dist"):
        AnnotateParameters(config={"filtering": {"tau_dist": -1}})
    with pytest.raises(ValidationError, match=r"config\.flow\.preset"):
        AnnotateParameters(config={"flow": {"preset": "slowest"}})
    with pytest.raises(ValidationError, match="concurrency"):
        AnnotateParameters(concurrency=0)
    bad = tmp_path / "config.json"
    bad.write_text('{"filtering": {"tau_dst": 1.0}}')
    cli = [sys.executable, "-m", "anthrotap.cli", "annotate", str(clip), "--out", str(tmp_path / "o")]
    for extra, field in ((["--tau-dist", "-1"], "filtering.tau_dist"), (["--config", str(bad)], "filtering.tau_dst")):
        done = subprocess.run(cli + extra, capture_output=True, text=True)
        assert done.returncode == 2 and field in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_letsdance_root_with_unexpected_files(tmp_path):
    rgb = tmp_path / "rgb"
    (rgb / "ballet").mkdir(parents=True)
    (rgb / "tango" / "nested").mkdir(parents=True)
    frame = np.zeros((8, 8, 3), np.uint8)
    for t in range(3):
        cv2.imwrite(str(rgb / "ballet" / f"abc_{t:04d}.jpg"), frame)
    for junk in ("ballet/notes.txt", "ballet/abc.jpg", "ballet/.DS_Store", "tango/x_0001.mp4"):
        (rgb / junk).write_text("junk")
    (tmp_path / "README").write_text("not part of rgb/")
    sources, skipped = discover_letsdance(tmp_path)
    assert [s.name for s in sources] == ["ballet/abc"] and len(sources[0].frames) == 3
    assert sorted(skipped) == sorted(str(rgb / p) for p in ("ballet/notes.txt", "ballet/abc.jpg", "ballet/.DS_Store",
                                                             "tango/x_0001.mp4", "tango/nested"))
    with pytest.raises(Exception, match="no rgb/ folder"):
        discover_letsdance(tmp_path / "rgb" / "ballet")
