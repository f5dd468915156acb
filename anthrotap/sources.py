"""Input discovery: video files, frame folders and Let's Dance roots -> named video sources.

Let's Dance (as public loaders read it): ``rgb/<category>/<clip_id>_<NNNN>.jpg`` with four-digit
frame numbers from 0001, sometimes nested as ``rgb/rgb/``; sibling folders (``flow_png/``,
``densepose/``) are ignored. Frames group into one video per (category, clip_id). Files that do
not fit the pattern are skipped and listed, never guessed into a video.
"""

import re
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError
from .video import FRAME_SUFFIXES, VIDEO_SUFFIXES, natural_key

__all__ = ["VideoSource", "discover_letsdance", "discover_inputs", "LETSDANCE_FPS"]

_LETSDANCE_FRAME = re.compile(r"^(?P<clip>.+)_(?P<index>\d{4})$")


@dataclass
class VideoSource:
    """One video to annotate: a file, a frame folder, or a list of frame files."""

    name: str  #: unique output name, e.g. ``ballet/abc123``
    path: str | None = None
    frames: list[str] = field(default_factory=list)
    fps: float | None = None  #: frame rate for frame lists (None: the decode default)

    @property
    def decode_input(self):
        return self.frames if self.frames else self.path


#: Frame rate of Let's Dance frame folders as AnthroTAP's training code reads them (its videos are
#: ``mp4_10fps``): frame folders carry no rate of their own.
LETSDANCE_FPS = 10.0


def discover_letsdance(root, fps: float = LETSDANCE_FPS) -> tuple[list[VideoSource], list[str]]:
    """Group a Let's Dance root into videos of frame rate ``fps`` (the rate the exported mp4s get).

    Returns
    -------
    sources : sorted by name
    skipped : files under ``rgb/`` that do not match ``<clip_id>_<NNNN>.<image>``
    """
    root = Path(root)
    rgb = root / "rgb"
    if (rgb / "rgb").is_dir():
        rgb = rgb / "rgb"
    if not rgb.is_dir():
        raise InputError(f"{root}: not a Let's Dance root (no rgb/ folder)")
    groups: dict[tuple[str, str], list[Path]] = {}
    skipped: list[str] = []
    for category in sorted(p for p in rgb.iterdir() if p.is_dir()):
        for file in category.iterdir():
            m = _LETSDANCE_FRAME.match(file.stem)
            if not file.is_file() or file.suffix.lower() not in FRAME_SUFFIXES or not m:
                skipped.append(str(file))
                continue
            groups.setdefault((category.name, m["clip"]), []).append(file)
    if not fps > 0:
        raise InputError(f"{root}: frame rate must be positive, got {fps}")
    sources = [VideoSource(name=f"{cat}/{clip}", frames=[str(f) for f in sorted(files, key=lambda f: natural_key(f.name))],
                           fps=float(fps))
               for (cat, clip), files in sorted(groups.items())]
    return sources, sorted(skipped)


def discover_inputs(paths) -> list[VideoSource]:
    """Video files and frame folders given directly (names from their stems, made unique)."""
    sources, seen = [], set()
    for p in paths:
        url = "://" in str(p)  # an object in a store (s3://bucket/clips/a.mp4): copied locally before decoding
        path = Path(str(p).split("://", 1)[1]) if url else Path(p)
        name = path.stem if path.suffix.lower() in VIDEO_SUFFIXES else path.name
        base, i = name, 1
        while name in seen:
            i += 1
            name = f"{base}_{i}"
        seen.add(name)
        sources.append(VideoSource(name=name, path=str(p).rstrip("/") if url else str(path)))
    return sources
