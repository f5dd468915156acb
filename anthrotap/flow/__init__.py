"""Dense optical flow between consecutive frames: the flow stage.

Works on a video as frames (T, H, W, 3) uint8 RGB. Produces forward flows F_{t->t+1} and
backward flows F_{t+1->t}, each (T-1, H, W, 2) float32 with [..., 0] = dx and [..., 1] = dy in
pixels (pixel centres at integer coordinates): frame_t(x) ~ frame_{t+1}(x + F_{t->t+1}(x)).

Backends (``FlowConfig.backend``):
- ``"dis"`` (default): OpenCV DIS, here;
- ``"precomputed"``: flows computed elsewhere (e.g. SEA-RAFT), read from files
  (:mod:`.precomputed`: a ``.npz`` or a folder of ``.flo`` files);
- ``"raft"``: a RAFT model (torchvision's architecture, :mod:`.raft`) with user-supplied weights.
"""

from pathlib import Path
from typing import Iterator, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field


__all__ = ["FlowConfig", "compute_flows", "iter_flows", "flow_pair", "quantise_flow", "FLOW_STORAGE_STEP"]

_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


class FlowConfig(BaseModel):
    """Optical-flow stage settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    backend: Literal["dis", "precomputed", "raft"] = "dis"
    preset: Literal["ultrafast", "fast", "medium"] = Field(
        "medium", description="OpenCV DIS preset (medium: ~0.2 px EPE, fast: ~0.4 px at 640x360)"
    )
    threads: int = Field(0, ge=0, description="OpenCV threads; 0 keeps OpenCV's default")
    precomputed_path: Path | None = Field(None, description="flows of this video: .npz or a folder of .flo files")
    raft_weights: Path | None = Field(None, description="state dict of torchvision's raft_large or raft_small")
    raft_iterations: int = Field(12, ge=1, le=64, description="RAFT refinement iterations")
    raft_device: str = Field("cpu", description="torch device of the RAFT backend")


def _gray(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if frame.ndim == 3 else frame


def flow_pair(dis, first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward flow of one pair of grayscale frames (H, W) uint8 -> 2 x (H, W, 2) float32."""
    fwd = dis.calc(first, second, None)
    bwd = dis.calc(second, first, None)
    return fwd, bwd


def _checked_frames(frames):
    """Frames left as they are when they look like (T, H, W[, 3]) uint8 (e.g. a cache array)."""
    if getattr(frames, "ndim", None) not in (3, 4) or getattr(frames, "dtype", None) != np.uint8:
        frames = np.asarray(frames)
        if frames.ndim not in (3, 4) or frames.dtype != np.uint8:
            raise ValueError(f"frames: expected (T, H, W[, 3]) uint8, got {frames.shape} {frames.dtype}")
    return frames


def iter_flows(frames, config: FlowConfig | None = None, quantised: bool = False) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Forward and backward flow of each consecutive pair, one pair at a time, by the configured backend.

    frames : (T, H, W, 3) uint8 RGB or (T, H, W) gray, any array-like read by ``frames[t]``
    (a cache array streams from disk). Each frame is read once and used by its two pairs.

    Yields T-1 pairs (F_{t->t+1}, F_{t+1->t}), each (H, W, 2) float32 (float16 if ``quantised``).
    """
    config = config or FlowConfig()
    frames = _checked_frames(frames)
    if config.backend == "precomputed":
        from ..errors import InputError
        from .precomputed import iter_precomputed

        if config.precomputed_path is None:
            raise InputError("flow: backend 'precomputed' needs precomputed_path")
        pairs = iter_precomputed(config.precomputed_path, int(frames.shape[0]), frames.shape[1:3])
    elif config.backend == "raft":
        from .raft import iter_raft

        pairs = iter_raft(frames, config)
    else:
        pairs = _iter_dis(frames, config)
    for f, b in pairs:
        yield (quantise_flow(f), quantise_flow(b)) if quantised else (f, b)


def _iter_dis(frames, config: FlowConfig) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    T = int(frames.shape[0])
    if config.threads:
        cv2.setNumThreads(config.threads)
    dis = cv2.DISOpticalFlow_create(_PRESETS[config.preset])
    previous = _gray(frames[0]) if T else None
    for t in range(T - 1):
        current = _gray(frames[t + 1])
        yield flow_pair(dis, previous, current)
        previous = current


def compute_flows(frames, config: FlowConfig | None = None, quantised: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward flow for every consecutive pair (all in memory; see
    :func:`iter_flows` to stream them).

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 RGB, or (T, H, W) uint8 gray
    config : FlowConfig, optional
    quantised : return the storage form (:func:`quantise_flow`, float16)

    Returns
    -------
    flow_fwd : (T-1, H, W, 2) float32 (float16 if ``quantised``)
    flow_bwd : (T-1, H, W, 2) float32 (float16 if ``quantised``)
    """
    frames = _checked_frames(frames)
    T, H, W = (int(v) for v in frames.shape[:3])
    fwd = np.empty((max(T - 1, 0), H, W, 2), np.float16 if quantised else np.float32)
    bwd = np.empty_like(fwd)
    for t, (f, b) in enumerate(iter_flows(frames, config, quantised)):
        fwd[t], bwd[t] = f, b
    return fwd, bwd


#: Flow is stored at this resolution (pixels): far below DIS's own error (median end-point error at body
#: vertices of rendered scenes 0.66 px with the medium preset, 1.45 px with fast: ``bench/flow.py``).
FLOW_STORAGE_STEP = 1.0 / 64.0


def quantise_flow(flow, step: float = FLOW_STORAGE_STEP) -> np.ndarray:
    """Round flow to multiples of ``step`` px and store as float16 (error <= step / 2 below 32 px,
    float16 spacing above). The zeroed low mantissa bits make it compress ~10x instead of ~1.2x.

    flow : (..., 2) float -> same shape float16
    """
    return (np.round(np.asarray(flow, np.float32) / step) * step).astype(np.float16)
