"""The bundled sample input: the Sports2D demo clip laid out like a Let's Dance root."""

from pathlib import Path

import cv2

from .video import DecodeConfig, read_frames

__all__ = ["make_letsdance_sample", "SAMPLE_CLIPS"]

#: (clip id, first frame, end frame) cut from the 230-frame Sports2D demo clip: two clips of 115
#: frames, each long enough for the AnthroTAP loader (95 frames: 48-frame windows at dilation 2).
SAMPLE_CLIPS = (("demo_a", 0, 115), ("demo_b", 115, 230))


def make_letsdance_sample(video, root, category: str = "sports2d", max_side: int = 640, clips=SAMPLE_CLIPS) -> Path:
    """Write ``root/rgb/<category>/<clip>_<NNNN>.jpg`` (numbering from 0001) from ``video``.

    Returns the root. Existing frames are overwritten; frames are written to a temporary name
    and renamed, so an interrupted run leaves no half-written JPEG.
    """
    frames, _ = read_frames(video, DecodeConfig(max_side=max_side))
    folder = Path(root) / "rgb" / category
    folder.mkdir(parents=True, exist_ok=True)
    for clip, start, end in clips:
        for i, frame in enumerate(frames[start:end], start=1):
            path = folder / f"{clip}_{i:04d}.jpg"
            tmp = path.with_name(path.stem + ".part.jpg")
            cv2.imwrite(str(tmp), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
            tmp.replace(path)
    return Path(root)
