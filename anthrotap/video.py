"""Video input: decode video files and folders of frames with OpenCV.

A source is a video file (mp4, avi, mov, mkv, webm, ...) or a folder of frames (jpg/png, natural
sort order: ``f2.png`` before ``f10.png``). Frames are returned as (T, H, W, 3) uint8 RGB.
Every source has a content hash: SHA-256 streamed over the file bytes (for a folder: over each
frame's name and bytes, in frame order), the root of all cache keys.
"""

import hashlib
import re
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .errors import VideoError

__all__ = [
    "VIDEO_SUFFIXES",
    "FRAME_SUFFIXES",
    "DecodeConfig",
    "VideoInfo",
    "natural_key",
    "list_frame_files",
    "content_hash",
    "probe",
    "read_frames",
    "stream_frames",
]

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
FRAME_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
_HASH_BLOCK = 1 << 20


class DecodeConfig(BaseModel):
    """Decode stage settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_frames: int | None = Field(None, gt=0, description="decode at most this many frames")
    max_side: int | None = Field(None, gt=0, description="downscale so the longer side is at most this (pixels)")
    folder_fps: float = Field(30.0, gt=0, description="frame rate assumed for frame folders")


class VideoInfo(BaseModel):
    """What a source holds (before ``max_frames`` / ``max_side``)."""

    model_config = ConfigDict(frozen=True)

    path: str
    kind: str = Field(description="'file' or 'folder'")
    fps: float
    width: int
    height: int
    n_frames: int
    content_hash: str


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically (``f2`` < ``f10``)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_frame_files(folder) -> list[Path]:
    """Image files of a frame folder in natural order (raises VideoError when there are none)."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES]
    if not files:
        raise VideoError(folder, f"frame folder holds no images ({', '.join(FRAME_SUFFIXES)})")
    return sorted(files, key=lambda p: natural_key(p.name))


def _hash_file(digest, path: Path) -> None:
    with open(path, "rb") as fh:
        while block := fh.read(_HASH_BLOCK):
            digest.update(block)


def _frame_source(path) -> tuple[Path, list[Path] | None]:
    """A source as (path, frame files): files for a frame folder or list, None for a video file."""
    if isinstance(path, (list, tuple)):
        files = [Path(f) for f in path]
        if not files:
            raise VideoError("<frame list>", "holds no frames")
        return files[0].parent, files
    path = Path(path)
    _check_exists(path)
    return path, (list_frame_files(path) if path.is_dir() else None)


def content_hash(path) -> str:
    """SHA-256 hex digest of a video file, a frame folder, or a list of frame files (streamed,
    constant memory). Frames hash with their file names, in natural order."""
    path, files = _frame_source(path)
    digest = hashlib.sha256()
    if files is None:
        _hash_file(digest, path)
        return digest.hexdigest()
    for frame in files:
        _check_exists(frame)
        digest.update(frame.name.encode() + b"\0")
        _hash_file(digest, frame)
    return digest.hexdigest()


def _check_exists(path: Path) -> None:
    if not path.exists():
        raise VideoError(path, "does not exist")
    if path.is_file() and path.stat().st_size == 0:
        raise VideoError(path, "is an empty file")


def _open_capture(path: Path) -> cv2.VideoCapture:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise VideoError(path, "cannot be opened as a video (unreadable, truncated, without frames, or not a video)")
    return cap


def _read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise VideoError(path, "is not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def probe(path) -> VideoInfo:
    """Frame rate, size, frame count and content hash of a source.

    The frame count of a video file is the number of frames that actually decode (container
    counts are unreliable for truncated files); this reads the whole file once.
    """
    path = Path(path)
    _check_exists(path)
    digest = content_hash(path)
    if path.is_dir():
        files = list_frame_files(path)
        first = _read_image(files[0])
        return VideoInfo(path=str(path), kind="folder", fps=DecodeConfig().folder_fps, width=first.shape[1],
                         height=first.shape[0], n_frames=len(files), content_hash=digest)
    cap = _open_capture(path)
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        n, size = 0, None
        while cap.grab():
            if size is None:
                ok, frame = cap.retrieve()
                if ok:
                    size = frame.shape[:2]
            n += 1
    finally:
        cap.release()
    if n == 0 or size is None:
        raise VideoError(path, "has no decodable frames")
    return VideoInfo(path=str(path), kind="file", fps=float(fps) if fps > 0 else DecodeConfig().folder_fps,
                     width=int(size[1]), height=int(size[0]), n_frames=n, content_hash=digest)


def _resize(frame: np.ndarray, max_side: int | None) -> np.ndarray:
    if max_side is None or max(frame.shape[:2]) <= max_side:
        return frame
    scale = max_side / max(frame.shape[:2])
    size = (max(1, round(frame.shape[1] * scale)), max(1, round(frame.shape[0] * scale)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def stream_frames(path, config: DecodeConfig | None = None) -> tuple[Iterator[np.ndarray], float]:
    """Decode a source one frame at a time (memory: one frame).

    Parameters and errors as :func:`read_frames`; errors about a frame are raised when the
    iterator reaches it.

    Returns
    -------
    frames : iterator of (H, W, 3) uint8 RGB, already downscaled to ``config.max_side``
    fps : float
    """
    config = config or DecodeConfig()
    limit = config.max_frames or np.inf
    path, files = _frame_source(path)
    if files is not None:
        return _folder_frames(files, limit, config.max_side), config.folder_fps
    cap = _open_capture(path)
    fps = cap.get(cv2.CAP_PROP_FPS) or config.folder_fps
    return _file_frames(cap, path, limit, config.max_side), float(fps)


def _folder_frames(files: list[Path], limit: float, max_side: int | None) -> Iterator[np.ndarray]:
    first = None
    for n, file in enumerate(files):
        if n >= limit:
            break
        _check_exists(file)
        image = _read_image(file)
        if first is None:
            first = image.shape
        elif image.shape != first:
            raise VideoError(file, f"frame size {image.shape[1]}x{image.shape[0]} differs from the "
                                   f"first frame's {first[1]}x{first[0]}")
        yield _resize(image, max_side)


def _file_frames(cap: cv2.VideoCapture, path: Path, limit: float, max_side: int | None) -> Iterator[np.ndarray]:
    n = 0
    try:
        while n < limit:
            ok, frame = cap.read()
            if not ok:
                break
            if frame.ndim == 2:
                frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
            n += 1
            yield _resize(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), max_side)
    finally:
        cap.release()
    if n == 0:
        raise VideoError(path, "has no decodable frames")


def read_frames(path, config: DecodeConfig | None = None) -> tuple[np.ndarray, float]:
    """Decode a source.

    Parameters
    ----------
    path : str or Path, or a list of frame files
        Video file, frame folder, or the frames of one clip (e.g. a Let's Dance group).
    config : DecodeConfig, optional

    Returns
    -------
    frames : (T, H, W, 3) uint8 RGB
    fps : float

    Raises
    ------
    VideoError
        Missing, empty, unreadable or zero-frame source; a frame folder with a broken image or
        with frames of different sizes.
    """
    frames, fps = stream_frames(path, config)
    return np.stack(list(frames)), fps
