import cv2
import numpy as np
import pytest

from anthrotap.errors import VideoError
from anthrotap.export import write_video
from anthrotap.video import DecodeConfig, content_hash, list_frame_files, natural_key, probe, read_frames


def frames(T=6, H=40, W=56, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    base = cv2.GaussianBlur(base, (5, 5), 0)
    return np.stack([np.roll(base, t, axis=1) for t in range(T)])


@pytest.fixture
def mp4(tmp_path):
    return write_video(tmp_path / "clip.mp4", frames(), 10.0)


@pytest.fixture
def folder(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    for t, f in enumerate(frames(T=11)):
        cv2.imwrite(str(d / f"img_{t + 1}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    return d


def test_video_file_round_trip(mp4):
    video, fps = read_frames(mp4)
    assert video.shape == (6, 40, 56, 3) and video.dtype == np.uint8 and fps == pytest.approx(10.0)
    info = probe(mp4)
    assert (info.n_frames, info.width, info.height, info.kind) == (6, 56, 40, "file")
    assert np.abs(video.astype(int) - frames().astype(int)).mean() < 12  # lossy codec, same content


def test_frame_folder_natural_order(folder):
    names = [p.name for p in list_frame_files(folder)]
    assert names[:3] == ["img_1.png", "img_2.png", "img_3.png"] and names[-1] == "img_11.png"
    video, fps = read_frames(folder, DecodeConfig(folder_fps=25))
    np.testing.assert_array_equal(video, frames(T=11))
    assert fps == 25


def test_natural_key():
    assert sorted(["f10", "f2", "F1"], key=natural_key) == ["F1", "f2", "f10"]


def test_max_frames_and_max_side(folder):
    video, _ = read_frames(folder, DecodeConfig(max_frames=4, max_side=28))
    assert video.shape == (4, 20, 28, 3)


def test_content_hash_is_stable_and_sensitive(folder, mp4, tmp_path):
    assert content_hash(folder) == content_hash(folder)
    assert content_hash(mp4) != content_hash(folder)
    img = folder / "img_3.png"
    data = bytearray(img.read_bytes())
    before = content_hash(folder)
    img.write_bytes(bytes(data[:-1]) + bytes([data[-1] ^ 1]))
    assert content_hash(folder) != before


@pytest.mark.parametrize("make, problem", [
    (lambda p: p / "missing.mp4", "does not exist"),
    (lambda p: (p / "empty.mp4").write_bytes(b"") and p / "empty.mp4" or p / "empty.mp4", "empty file"),
    (lambda p: (p / "text.mp4").write_text("not a video " * 100) and p / "text.mp4", "cannot be opened"),
])
def test_bad_files_name_the_file(tmp_path, make, problem):
    path = make(tmp_path)
    with pytest.raises(VideoError, match=problem) as err:
        read_frames(path)
    assert str(path) in str(err.value)


def test_truncated_mp4(mp4, tmp_path):
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(mp4.read_bytes()[:200])
    with pytest.raises(VideoError, match="cut.mp4"):
        read_frames(cut)


def test_folder_with_mixed_sizes(folder):
    cv2.imwrite(str(folder / "img_12.png"), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(VideoError, match="img_12.png.*differs"):
        read_frames(folder)


def test_folder_with_broken_image(folder):
    (folder / "img_5.png").write_bytes(b"garbage")
    with pytest.raises(VideoError, match="img_5.png"):
        read_frames(folder)


def test_empty_folder(tmp_path):
    with pytest.raises(VideoError, match="no images"):
        read_frames(tmp_path)


def test_zero_frame_video_is_rejected(tmp_path):
    path = tmp_path / "zero.mp4"
    cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (32, 32)).release()
    assert path.stat().st_size > 0  # a container with no frames
    with pytest.raises(VideoError, match="zero.mp4"):
        read_frames(path)


def test_single_frame_video(tmp_path):
    path = write_video(tmp_path / "one.mp4", frames(T=1), 10.0)
    video, _ = read_frames(path)
    assert video.shape[0] == 1 and probe(path).n_frames == 1
