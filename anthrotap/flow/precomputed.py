"""Optical flow computed elsewhere (SEA-RAFT, RAFT, ...), read from files.

Two layouts (``anthrotap-flow-v1``), both with the project's convention: ``[..., 0]`` = dx,
``[..., 1]`` = dy in pixels, pixel centres at integer coordinates, frame_t(x) ~
frame_{t+1}(x + F_{t->t+1}(x)):

- a ``.npz`` file (read with ``allow_pickle=False``) holding ``forward`` and ``backward``, each
  (T-1, h, w, 2) float16 or float32, and optionally ``format`` = "anthrotap-flow-v1";
- a folder of Middlebury ``.flo`` files, ``forward_00000.flo`` ... and ``backward_00000.flo`` ...
  (pair t: frame t to t+1, and t+1 to t), as RAFT/SEA-RAFT's ``writeFlow`` writes them. Pairs
  are read one at a time.

Flows for frames of another size than the decoded video (same aspect) are resized bilinearly
and their vectors scaled. Every error names the file and what is wrong with it.
"""

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..errors import InputError

__all__ = ["FLOW_FORMAT", "read_flo", "write_flo", "iter_precomputed", "save_flow_npz", "precomputed_digest_files"]

FLOW_FORMAT = "anthrotap-flow-v1"
_FLO_MAGIC = 202021.25


def write_flo(path, flow: np.ndarray) -> None:
    """Write one (H, W, 2) flow as a Middlebury ``.flo`` file."""
    flow = np.asarray(flow, np.float32)
    H, W = flow.shape[:2]
    with open(path, "wb") as fh:
        np.array([_FLO_MAGIC], np.float32).tofile(fh)
        np.array([W, H], np.int32).tofile(fh)
        flow.tofile(fh)


def read_flo(path) -> np.ndarray:
    """Read a Middlebury ``.flo`` file -> (H, W, 2) float32."""
    path = Path(path)
    with open(path, "rb") as fh:
        magic = np.fromfile(fh, np.float32, 1)
        if magic.size != 1 or magic[0] != _FLO_MAGIC:
            raise InputError(f"{path}: not a .flo file (bad magic number)")
        size = np.fromfile(fh, np.int32, 2)
        if size.size != 2 or (size <= 0).any() or size.prod() > 1 << 28:
            raise InputError(f"{path}: bad .flo header (width, height = {size.tolist()})")
        W, H = (int(v) for v in size)
        data = np.fromfile(fh, np.float32, H * W * 2)
    if data.size != H * W * 2:
        raise InputError(f"{path}: truncated .flo file ({data.size} of {H * W * 2} values)")
    return data.reshape(H, W, 2)


def save_flow_npz(path, forward: np.ndarray, backward: np.ndarray) -> None:
    """Write flows in the ``.npz`` layout (compressed)."""
    np.savez_compressed(path, forward=np.asarray(forward), backward=np.asarray(backward), format=np.array(FLOW_FORMAT))


def _resize(flow: np.ndarray, H: int, W: int, source: str) -> np.ndarray:
    h, w = flow.shape[:2]
    if (h, w) == (H, W):
        return flow
    sx, sy = W / w, H / h
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise InputError(f"{source}: flow is for {w}x{h} frames but the video is {W}x{H} (aspect differs)")
    out = cv2.resize(flow, (W, H), interpolation=cv2.INTER_LINEAR)
    return out * np.array([sx, sy], np.float32)


def _check(flow, source: str, what: str) -> np.ndarray:
    flow = np.asarray(flow, np.float32)
    if flow.ndim != 3 or flow.shape[-1] != 2:
        raise InputError(f"{source}: {what}: expected (H, W, 2), got {flow.shape}")
    if not np.isfinite(flow).all():
        raise InputError(f"{source}: {what}: NaN or inf values")
    return flow


def _folder_pairs(folder: Path) -> tuple[list[Path], list[Path]]:
    fwd = sorted(folder.glob("forward_*.flo"))
    bwd = sorted(folder.glob("backward_*.flo"))
    expect = lambda kind, n: [folder / f"{kind}_{t:05d}.flo" for t in range(n)]
    if fwd != expect("forward", len(fwd)) or bwd != expect("backward", len(bwd)):
        raise InputError(f"{folder}: flow files must be forward_00000.flo ... and backward_00000.flo ..., numbered "
                         "from 0 without gaps")
    if len(fwd) != len(bwd):
        raise InputError(f"{folder}: {len(fwd)} forward but {len(bwd)} backward .flo files")
    return fwd, bwd


def precomputed_digest_files(path) -> list[Path]:
    """The files whose bytes a precomputed flow's content key covers (the file, or the folder's .flo files)."""
    path = Path(path)
    if path.is_dir():
        fwd, bwd = _folder_pairs(path)
        return fwd + bwd
    if path.is_file():
        return [path]
    raise InputError(f"{path}: precomputed flow not found")


def iter_precomputed(path, n_frames: int, frame_size_hw) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Forward and backward flow of each consecutive pair from ``path`` (file or folder), resized
    to ``frame_size_hw``; there must be exactly ``n_frames - 1`` pairs.

    Yields T-1 pairs of (H, W, 2) float32.
    """
    path = Path(path)
    H, W = (int(v) for v in frame_size_hw)
    want = max(int(n_frames) - 1, 0)
    if path.is_dir():
        fwd, bwd = _folder_pairs(path)
        if len(fwd) != want:
            raise InputError(f"{path}: {len(fwd)} flow pairs for a video of {n_frames} frames (expected {want})")
        for f, b in zip(fwd, bwd):
            yield (_resize(_check(read_flo(f), str(f), "flow"), H, W, str(f)),
                   _resize(_check(read_flo(b), str(b), "flow"), H, W, str(b)))
        return
    if not path.is_file():
        raise InputError(f"{path}: precomputed flow not found")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # zip/npy errors of every kind: a bad file, said as such
        raise InputError(f"{path}: not a readable .npz file ({exc})") from None
    with data:
        for key in ("forward", "backward"):
            if key not in data.files:
                raise InputError(f"{path}: missing array {key!r} (has {sorted(data.files)})")
        if "format" in data.files and str(data["format"]) != FLOW_FORMAT:
            raise InputError(f"{path}: format {str(data['format'])!r}, expected {FLOW_FORMAT!r}")
        fwd, bwd = data["forward"], data["backward"]
        for key, arr in (("forward", fwd), ("backward", bwd)):
            if arr.ndim != 4 or arr.shape[-1] != 2:
                raise InputError(f"{path}: {key}: expected (T-1, H, W, 2), got {arr.shape}")
            if arr.shape[0] != want:
                raise InputError(f"{path}: {key}: {arr.shape[0]} pairs for a video of {n_frames} frames (expected {want})")
        if fwd.shape != bwd.shape:
            raise InputError(f"{path}: forward {fwd.shape} and backward {bwd.shape} differ")
        for t in range(want):
            yield (_resize(_check(fwd[t], str(path), f"forward[{t}]"), H, W, str(path)),
                   _resize(_check(bwd[t], str(path), f"backward[{t}]"), H, W, str(path)))
