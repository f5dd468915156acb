"""Export of pseudo-labels in the formats point-tracking trainers read, and overlay videos.

Inside the library tracks are points-major (N, T, 2) xy pixels with (N, T) visibility. The
AnthroTAP / LocoTrack training ``.npy`` is frames-major (T, N, 2) with ``occlusion`` True where a
point is occluded or filtered out; conversion happens only here.
"""

import contextlib
import functools
import glob
import os
import pickle
import re
import uuid
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ._checks import as_array, as_frames
from ._process import process_alive
from .errors import InputError

__all__ = [
    "ExportConfig",
    "select_trainable_tracks",
    "training_record",
    "save_training_npy",
    "load_training_npy",
    "tapvid_entry",
    "save_tapvid_pickle",
    "merge_tapvid_pickles",
    "write_overlay_video",
    "draw_mesh_points",
    "write_mesh_overlay_video",
    "draw_overlay",
    "safe_name",
    "output_stem",
    "write_video",
    "export_video_labels",
]

#: Fewest frames a video needs for the AnthroTAP training loader: it samples 48-frame windows at
#: dilation 2, i.e. (48 - 1) * 2 + 1 = 95 frames, and skips (then fails on) shorter label files.
MIN_TRAINING_FRAMES = 95


class ExportConfig(BaseModel):
    """Export stage settings."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_visible_frames: int = Field(4, ge=1, description="drop tracks with fewer labelled-visible frames")
    min_training_frames: int = Field(MIN_TRAINING_FRAMES, ge=0, description=(
        "videos with fewer frames are reported as not trainable and get no labels/<name>.npy (the AnthroTAP "
        "loader's 48-frame windows at dilation 2 need 95); 0 keeps every video"))
    tapvid_pickle: bool = Field(False, description="also write a TAP-Vid pickle per clip (and one for the dataset)")
    overlay: bool = Field(True, description="write an overlay video of the kept tracks")
    overlay_tracks: int = Field(300, ge=1, description="tracks drawn in the overlay")
    overlay_trail: int = Field(8, ge=0, description="trail length in frames")


@contextlib.contextmanager
def _staged(path):
    """Yield a temporary sibling of ``path`` (same suffix, unique to this writer) that replaces
    ``path`` only when the block succeeds, so readers never see a partial file and concurrent
    writers of one output never share a temporary; a failed write leaves no temporary, and
    temporaries of writers that were killed are removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_partials(path)
    tmp = path.with_name(f"{path.stem}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}")
    try:
        yield tmp
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _remove_dead_partials(path: Path) -> None:
    for item in path.parent.glob(f"{glob.escape(path.stem)}.partial-*{path.suffix}"):
        pid = item.name[len(path.stem) + len(".partial-"):].split("-")[0]
        if pid.isdigit() and not process_alive(int(pid)):
            item.unlink(missing_ok=True)


def select_trainable_tracks(label_visible, min_visible_frames: int = 4) -> np.ndarray:
    """(N,) bool: tracks with at least ``min_visible_frames`` labelled-visible frames."""
    return np.asarray(label_visible, bool).sum(axis=1) >= min_visible_frames


def training_record(tracks, label_visible, size_hw, video_path: str, person=None, vertex=None,
                    body_model: str | None = None) -> dict:
    """The dict stored in an AnthroTAP training ``.npy``.

    Parameters
    ----------
    tracks : (N, T, 2) float, pixel xy (NaN allowed where not labelled)
    label_visible : (N, T) bool, True where the label may be trained on as visible
    size_hw : (int, int)
    video_path : str, relative to the data root
    person : (N,) int, optional: the person track each point lies on
    vertex : (N,) int, optional: the body-model vertex id of each point
    body_model : str, optional: the body model the vertex ids index ("anny", "smpl")

    Returns
    -------
    dict: tracks (T, N, 2) float32 finite, occlusion (T, N) bool, video_size (h, w), video_path;
    and, where given, person (N,) int32, vertex (N,) int32, body_model str. The AnthroTAP loader
    reads tracks, occlusion, video_size and video_path by name and ignores the other keys.
    """
    dims: dict = {}
    X = as_array(tracks, "tracks", "N,T,2", dims, dtype=np.float32).copy()
    vis = as_array(label_visible, "label_visible", "N,T", dims).astype(bool)
    finite = np.isfinite(X).all(axis=-1)
    vis = vis & finite
    X = _fill_gaps(X, finite)
    record = {
        "tracks": np.ascontiguousarray(X.transpose(1, 0, 2)),
        "occlusion": np.ascontiguousarray(~vis.T),
        "video_size": (int(size_hw[0]), int(size_hw[1])),
        "video_path": str(video_path),
    }
    for name, ids in (("person", person), ("vertex", vertex)):
        if ids is not None:
            record[name] = as_array(ids, name, "N", dims).astype(np.int32)
    if body_model is not None:
        record["body_model"] = str(body_model)
    return record


def _fill_gaps(X: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """Replace non-finite positions by the nearest finite one of the same track (0 if none)."""
    N, T, _ = X.shape
    idx = np.where(finite, np.arange(T)[None], -1)
    prev = np.maximum.accumulate(idx, axis=1)
    nxt = np.where(finite, np.arange(T)[None], T)
    nxt = np.minimum.accumulate(nxt[:, ::-1], axis=1)[:, ::-1]
    src = np.where(prev >= 0, prev, nxt)
    rows = np.arange(N)[:, None]
    filled = np.where((src < T)[..., None], X[rows, np.clip(src, 0, T - 1)], 0.0)
    return filled.astype(np.float32)


def save_training_npy(path, record: dict) -> Path:
    """Write ``record`` with ``np.save`` (the reference loader reads it with allow_pickle)."""
    if not np.isfinite(record["tracks"]).all():
        raise InputError(f"{path}: refusing to write non-finite track positions")
    with _staged(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, record, allow_pickle=True)
    return Path(path)


def load_training_npy(path) -> dict:
    """Read a training ``.npy`` written by :func:`save_training_npy` (trusted local file)."""
    return np.load(path, allow_pickle=True).item()


def tapvid_entry(video, tracks, label_visible) -> dict:
    """One TAP-Vid pickle entry.

    Parameters
    ----------
    video : (T, H, W, 3) uint8 RGB
    tracks : (N, T, 2) float, pixel xy
    label_visible : (N, T) bool

    Returns
    -------
    dict: video (T, H, W, 3) uint8, points (N, T, 2) float32 in [0, 1], occluded (N, T) bool
    """
    dims: dict = {}
    video = as_array(video, "video", "T,H,W,3", dims)
    X = as_array(tracks, "tracks", "N,T,2", dims, dtype=np.float64)
    vis = as_array(label_visible, "label_visible", "N,T", dims).astype(bool)
    finite = np.isfinite(X).all(axis=-1)
    X = _fill_gaps(X.astype(np.float32), finite).astype(np.float64)
    H, W = dims["H"], dims["W"]
    # raster (pixel centres at integers) -> TAP-Vid's [0, 1] with pixel edges at 0 and 1
    points = (X + 0.5) / np.array([W, H])
    return {"video": video.astype(np.uint8), "points": points.astype(np.float32), "occluded": ~(vis & finite)}


def save_tapvid_pickle(path, entries: dict) -> Path:
    """Write {name: tapvid_entry} with pickle (a format of trusted local files)."""
    with _staged(path) as tmp, open(tmp, "wb") as fh:
        pickle.dump(entries, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return Path(path)


def merge_tapvid_pickles(path, files, trust: bool = True) -> Path:
    """One TAP-Vid pickle {clip: entry} from per-clip pickles written by :func:`save_tapvid_pickle`
    in this run, in the layout tapnet's DAVIS reader loads as one file. The reader holds the whole
    dataset in memory, and so does this (one copy of every clip's frames).

    ``trust``: the files are this run's own outputs (pickles run code: pass False for others)."""
    if not trust:
        raise InputError("merge_tapvid_pickles: unpickling runs code; only this run's own files (trust=True)")
    merged: dict = {}
    for file in files:
        with open(file, "rb") as fh:
            part = pickle.load(fh)
        clash = set(part) & set(merged)
        if clash:
            raise InputError(f"{file}: clip names {sorted(clash)[:3]} already in the dataset pickle")
        merged.update(part)
    return save_tapvid_pickle(path, merged)


#: Track overlays cycle through this many colours (tracks of one colour are drawn in one call).
OVERLAY_PALETTE = 24


def _colours(n: int) -> np.ndarray:
    if n == 0:
        return np.zeros((0, 3), np.uint8)
    hue = (np.arange(n) * 0.61803398875 % 1.0 * 179).astype(np.uint8)
    hsv = np.stack([hue, np.full(n, 220, np.uint8), np.full(n, 255, np.uint8)], -1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


@functools.lru_cache(maxsize=16)
def _stamp(radius: int, filled: bool) -> np.ndarray:
    """(S, 2) integer (dx, dy) offsets of a dot (``filled``) or a one-pixel ring of ``radius``
    (cached: read only)."""
    d = np.arange(-radius, radius + 1)
    dx, dy = np.meshgrid(d, d)
    r = np.hypot(dx, dy)
    keep = r <= radius + 0.5 if filled else np.abs(r - radius) <= 0.5
    offsets = np.stack([dx[keep], dy[keep]], 1)
    offsets.setflags(write=False)
    return offsets


class OverlayPainter:
    """Draws one video's track trails frame by frame: filled dots where visible, rings where
    occluded, the last ``trail`` steps as anti-aliased lines. Everything that does not depend on
    the frame (rounded positions, which segments are drawn, tracks grouped by colour) is worked
    out once per video here, not once per frame.

    tracks : (N, T, 2) xy pixels (NaN skipped); visible : (N, T) bool; colours : (N, 3) uint8.
    ``paint(frame, t)`` -> (H, W, 3) uint8, the frame drawn on (a copy); trails of one colour
    are one OpenCV call, later tracks on top. ``paint(frame, t, bgr=True)`` returns it in BGR
    order, as OpenCV's video writer takes it (the conversion is the copy).
    """

    def __init__(self, tracks, visible, colours, trail: int = 8):
        tracks = np.asarray(tracks, np.float64)
        visible = np.asarray(visible, bool)
        colours = np.asarray(colours, np.uint8)
        finite = np.isfinite(tracks).all(-1)  # (N, T)
        self._centre = np.where(finite[..., None], np.round(np.where(finite[..., None], tracks, 0)), 0).astype(np.int64)
        self._finite, self._visible, self._colours, self._trail = finite, visible, colours, int(trail)
        drawn = visible & finite
        seg_ok = drawn[:, :-1] & drawn[:, 1:]  # (N, T-1): segment t -> t+1 drawn
        packed = colours.astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])  # one integer per colour
        keys, group = np.unique(packed, return_inverse=True)
        # per colour (in ascending packed order): its tracks (ascending), their segments' ends
        self._groups = []
        for g, key in enumerate(keys):
            who = np.flatnonzero(group.reshape(-1) == g)
            ends = np.stack([self._centre[who, :-1], self._centre[who, 1:]], 2).astype(np.int32)  # (n, T-1, 2, 2)
            self._groups.append(((int(key >> 16), int(key >> 8 & 255), int(key & 255)), seg_ok[who], ends))

    def paint(self, frame, t: int, bgr: bool = False) -> np.ndarray:
        out = cv2.cvtColor(frame, cv2.COLOR_RGB2BGR) if bgr else frame.copy()
        colours = self._colours[:, ::-1] if bgr else self._colours
        H, W = out.shape[:2]
        radius = max(1, round(max(frame.shape[:2]) / 320))
        t0 = max(0, t - self._trail)
        if t > t0:
            for colour, ok, ends in self._groups:
                window = ok[:, t0:t]
                if window.any():  # segments in (track, step) order, as one polylines call
                    cv2.polylines(out, ends[:, t0:t][window], False, colour[::-1] if bgr else colour, 1, cv2.LINE_AA)
        ok = self._finite[:, t]
        for filled in (False, True):  # dots over rings
            who = np.flatnonzero(ok & (self._visible[:, t] == filled))
            if not len(who):
                continue
            offsets = _stamp(radius, filled)
            centre = self._centre[who, t]  # (n, 2)
            x, y = centre[:, :1] + offsets[:, 0], centre[:, 1:] + offsets[:, 1]  # (n, S) each
            inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            # point-major pixel order, so each point's colour repeats over its own pixels
            out.reshape(-1, 3)[(y * W + x)[inside]] = np.repeat(colours[who], inside.sum(1), axis=0)
        return out


def draw_overlay(frame, tracks, visible, t: int, colours, trail: int = 8) -> np.ndarray:
    """Draw track trails up to frame ``t``: filled dots where visible, rings where occluded (one
    frame of :class:`OverlayPainter`).

    frame : (H, W, 3) uint8 RGB; tracks : (N, T, 2); visible : (N, T) bool (NaN positions skipped);
    colours : (N, 3) uint8.
    """
    return OverlayPainter(tracks, visible, colours, trail).paint(frame, t)


def write_overlay_video(path, frames, tracks, visible, fps: float, max_tracks: int = 300, trail: int = 8,
                        seed: int = 0) -> Path:
    """Write an mp4 (``mp4v``) with kept tracks drawn over the frames (frames drawn in this thread
    while the previous ones are encoded in another).

    frames : (T, H, W, 3) uint8 RGB; tracks : (N, T, 2); visible : (N, T) bool
    """
    dims: dict = {}
    frames = as_frames(frames, dims=dims)
    tracks = as_array(tracks, "tracks", "N,T,2", dims)
    visible = as_array(visible, "visible", "N,T", dims).astype(bool)
    N = dims["N"]
    if N > max_tracks:
        pick = np.sort(np.random.default_rng(seed).choice(N, max_tracks, replace=False))
        tracks, visible = tracks[pick], visible[pick]
    colours = _colours(OVERLAY_PALETTE)[np.arange(len(tracks)) % OVERLAY_PALETTE]  # few colours: one draw call each
    painter = OverlayPainter(tracks, visible, colours, trail)
    overlay = (painter.paint(frame, t, bgr=True) for t, frame in enumerate(_read_ahead(frames)))
    return _write_frames(path, overlay, (dims["W"], dims["H"]), fps, bgr=True)


def draw_mesh_points(frame, points, person, colours, alpha: float = 0.5) -> np.ndarray:
    """Blend projected mesh points over a frame, one colour per person: each point's pixel and
    its right, lower and lower-right neighbours become ``alpha`` times the per-channel maximum of
    their upper-left 2x2 block in the frame with the points drawn (a 2x2 dilation), plus
    ``1 - alpha`` times the frame.

    frame : (H, W, 3) uint8 RGB; points : (M, 2) pixel xy (NaN skipped); person : (M,) int;
    colours : (P, 3) uint8. Only the box around the points (grown by 2 px, all a 2x2 dilation
    reads) is worked on: people cover a fraction of the frame.
    """
    H, W = frame.shape[:2]
    ok = np.isfinite(points).all(-1)
    xy = np.round(points[ok]).astype(np.int64)
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
    xy, who = xy[inside], np.asarray(person)[ok][inside]
    out = frame.copy()
    if not len(xy):
        return out
    x0, y0 = max(int(xy[:, 0].min()) - 2, 0), max(int(xy[:, 1].min()) - 2, 0)
    x1, y1 = min(int(xy[:, 0].max()) + 3, W), min(int(xy[:, 1].max()) + 3, H)
    sub = frame[y0:y1, x0:x1]
    col, row = xy[:, 0] - x0, xy[:, 1] - y0
    kernel = np.ones((2, 2), np.uint8)
    layer = sub.copy()
    layer[row, col] = colours[who]
    layer = cv2.dilate(layer, kernel)
    mask = np.zeros(sub.shape[:2], np.uint8)
    mask[row, col] = 1
    mask = cv2.dilate(mask, kernel).astype(bool)
    out[y0:y1, x0:x1][mask] = (alpha * layer[mask] + (1 - alpha) * sub[mask]).astype(np.uint8)
    return out


def write_mesh_overlay_video(path, frames, mesh_points, tracked, fps: float) -> Path:
    """Write an mp4 with each person's projected mesh points blended over the frames.

    frames : (T, H, W, 3) uint8 RGB; mesh_points : (P, T, M, 2) pixel xy; tracked : (P, T) bool
    """
    dims: dict = {}
    frames = as_frames(frames, dims=dims)
    pts = as_array(mesh_points, "mesh_points", "P,T,M,2", dims)
    tracked = as_array(tracked, "tracked", "P,T", dims).astype(bool)
    colours = _colours(dims["P"])

    def frame_at(t):
        people = np.flatnonzero(tracked[:, t])
        if people.size == 0:
            return frames[t]
        return draw_mesh_points(frames[t], pts[people, t].reshape(-1, 2),
                                np.repeat(people, dims["M"]), colours)

    return _write_frames(path, (frame_at(t) for t in range(dims["T"])), (dims["W"], dims["H"]), fps)


def safe_name(name: str) -> str:
    """A file-name stem derived from an input name that cannot escape the output folder."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", str(name)).strip("._")
    if not stem:
        raise InputError(f"cannot derive an output name from {name!r}")
    return stem[:200]


def output_stem(source_name: str) -> str:
    """The file stem of a video's outputs: ``ballet/abc`` -> ``ballet__abc`` (never escapes)."""
    return safe_name(str(source_name).replace("/", "__"))


def write_video(path, frames, fps: float) -> Path:
    """Write (T, H, W, 3) uint8 RGB frames as an mp4 (``mp4v``), atomically."""
    frames = as_frames(frames)
    return _write_frames(path, iter(frames), (frames.shape[2], frames.shape[1]), fps)


def _read_ahead(frames, depth: int = 8):
    """Yield ``frames[0], frames[1], ...`` read by a second thread up to ``depth`` frames ahead
    (a cached video's chunks are decompressed while this thread draws on the previous frames);
    an error reading a frame is raised here, at that frame."""
    import queue
    import threading

    pending: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def read():
        try:
            for t in range(len(frames)):
                if stop.is_set():
                    return
                pending.put((True, frames[t]))
        except Exception as exc:  # noqa: BLE001 - re-raised in the consuming thread
            pending.put((False, exc))
            return
        pending.put((True, None))

    worker = threading.Thread(target=read, name="anthrotap-read", daemon=True)
    worker.start()
    try:
        while True:
            ok, item = pending.get()
            if not ok:
                raise item
            if item is None:
                return
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # let a reader blocked on a full queue finish
            try:
                pending.get(timeout=0.05)
            except queue.Empty:
                pass


def _write_frames(path, frames, size_wh: tuple[int, int], fps: float, bgr: bool = False) -> Path:
    """Stream RGB frames (BGR with ``bgr``) into ``path`` (written under a temporary name, then
    renamed). The frames are produced (read, drawn) in this thread while a second one encodes
    them (OpenCV releases the GIL), at most a few frames apart."""
    import queue
    import threading

    with _staged(path) as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), tuple(size_wh))
        if not writer.isOpened():
            raise InputError(f"{path}: OpenCV cannot write mp4 video here")
        pending: queue.Queue = queue.Queue(maxsize=4)
        failed: list = []

        def encode():
            while (frame := pending.get()) is not None:
                if not failed:
                    try:
                        writer.write(frame if bgr else cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
                    except Exception as exc:  # noqa: BLE001 - re-raised in the producing thread
                        failed.append(exc)

        worker = threading.Thread(target=encode, name="anthrotap-encode", daemon=True)
        worker.start()
        try:
            for frame in frames:
                if failed:
                    break
                pending.put(frame)
        finally:
            pending.put(None)
            worker.join()
            writer.release()
        if failed:
            raise failed[0]
    return Path(path)


def export_video_labels(out_root, name: str, frames, fps: float, tracks, label_visible,
                        config: ExportConfig | None = None, video_relpath: str | None = None, person=None,
                        vertex=None, body_model: str | None = None, labels: bool | None = None) -> dict:
    """Write every output of one video under ``out_root``.

    Layout: ``videos/<name>.mp4`` (the frames, unless ``video_relpath`` names an existing video
    under ``out_root`` with exactly these frames), ``labels/<name>.npy`` (training format; only
    for a trainable video), ``overlays/<name>.mp4`` and, if asked, ``tapvid/<name>.pkl``.

    Parameters
    ----------
    frames : (T, H, W, 3) uint8 RGB
    tracks : (N, T, 2) float; label_visible : (N, T) bool
    person, vertex : (N,) int, optional, stored per track in the label record
    labels : write ``labels/<name>.npy``; default: when T >= ``config.min_training_frames``
        (a stale label file of this name is removed otherwise, so the loader never reads it)

    Returns
    -------
    dict of output paths (str) and ``tracks_exported``
    """
    config = config or ExportConfig()
    out_root = Path(out_root)
    stem = safe_name(name)
    frames = as_frames(frames)
    keep = select_trainable_tracks(label_visible, config.min_visible_frames)
    tracks = np.asarray(tracks)[keep]
    label_visible = np.asarray(label_visible, bool)[keep]
    person = None if person is None else np.asarray(person)[keep]
    vertex = None if vertex is None else np.asarray(vertex)[keep]
    outputs: dict = {"tracks_exported": int(keep.sum())}
    if video_relpath is None:
        video_relpath = f"videos/{stem}.mp4"
        write_video(out_root / video_relpath, frames, fps)
    outputs["video"] = str(out_root / video_relpath)
    labels_path = out_root / "labels" / f"{stem}.npy"
    if labels is None:
        labels = frames.shape[0] >= config.min_training_frames
    if labels:
        record = training_record(tracks, label_visible, frames.shape[1:3], video_relpath, person, vertex, body_model)
        outputs["labels"] = str(save_training_npy(labels_path, record))
    else:
        labels_path.unlink(missing_ok=True)
    if config.overlay:
        outputs["overlay"] = str(write_overlay_video(out_root / "overlays" / f"{stem}.mp4", frames, tracks,
                                                     label_visible, fps, config.overlay_tracks, config.overlay_trail))
    else:
        (out_root / "overlays" / f"{stem}.mp4").unlink(missing_ok=True)
    if config.tapvid_pickle:  # the TAP-Vid format holds the video itself: loaded whole here
        entry = tapvid_entry(np.asarray(frames), tracks, label_visible)
        outputs["tapvid"] = str(save_tapvid_pickle(out_root / "tapvid" / f"{stem}.pkl", {stem: entry}))
    else:
        (out_root / "tapvid" / f"{stem}.pkl").unlink(missing_ok=True)
    return outputs
