"""BlazePose run directly on the two TFLite models inside the mediapipe wheel.

The same models, pre- and post-processing as mediapipe's pose graphs (person detector on a
224 x 224 letterbox with SSD anchors and weighted non-maximum suppression; the person's rotated
square ROI from the detector's hip-centre and body-circle keypoints, scaled 1.25; the landmark
model on that ROI warped to 256 x 256; visibility and presence through a sigmoid; landmarks
refined on the model's heatmap; world landmarks turned by the ROI's rotation; the next frame's
ROI from the two auxiliary landmarks), run through the LiteRT interpreter (``ai-edge-litert``)
without mediapipe's graph runtime, which costs about twice the models' own time per call
(docs/mesh_recovery.md). Checked against mediapipe's own ``PoseLandmarker`` on real frames
(tests/test_blazepose.py).

Coordinates: image pixels, x right, y down, pixel centres at integer coordinates.
"""

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import AnthroTAPError, InputError

__all__ = ["Roi", "Pose", "BlazePose", "model_files"]

_DET_SIZE = 224
_LMK_SIZE = 256
_N_ALL = 39  # 33 body landmarks + 6 auxiliary (33: hip centre, 34: body-circle point, ...)


#: (name, shape) of the landmark model's outputs, in the order read: 39 landmarks x 5, the pose
#: flag, the segmentation logits, the heatmaps of the 39 landmarks, 39 world landmarks x 3
_LMK_OUTPUTS = (("Identity", (1, 195)), ("Identity_1", (1, 1)), ("Identity_2", (1, 256, 256, 1)),
                ("Identity_3", (1, 64, 64, 39)), ("Identity_4", (1, 117)))


def model_files(landmark_model=None) -> tuple[Path, Path]:
    """(detector, landmark model) tflite files: both inside the installed mediapipe wheel, or the
    landmark model given (a file of the same interface, e.g. ``pose_landmark_heavy.tflite``)."""
    # found, not imported: importing mediapipe costs ~0.5 s (it pulls in matplotlib), and the LiteRT
    # runtime needs only these two files
    spec = importlib.util.find_spec("mediapipe")
    if spec is None or not spec.submodule_search_locations:
        raise AnthroTAPError("mediapipe is not installed; run scripts/setup.sh")
    modules = Path(list(spec.submodule_search_locations)[0]) / "modules"
    files = (modules / "pose_detection" / "pose_detection.tflite", modules / "pose_landmark" / "pose_landmark_full.tflite")
    for file in files:
        if not file.is_file():
            raise AnthroTAPError(f"{file}: missing from the mediapipe package (need mediapipe 0.10.14)")
    if landmark_model is not None:
        given = Path(landmark_model)
        if not given.is_file():
            raise InputError(f"{given}: the landmark model named by detection.landmark_model_path does not exist")
        files = (files[0], given)
    return files


def _landmark_input(interpreter, path) -> int:
    """The input index of a landmark model, checked to take one 256x256 RGB float image."""
    inputs = interpreter.get_input_details()
    if len(inputs) != 1 or tuple(int(v) for v in inputs[0]["shape"]) != (1, _LMK_SIZE, _LMK_SIZE, 3) or \
            np.dtype(inputs[0]["dtype"]) != np.float32:
        raise InputError(f"{path}: not a BlazePose landmark model: input "
                         f"{[(tuple(int(v) for v in d['shape']), np.dtype(d['dtype']).name) for d in inputs]}, "
                         f"expected one (1, {_LMK_SIZE}, {_LMK_SIZE}, 3) float32 image")
    return inputs[0]["index"]


def _anchors() -> np.ndarray:
    """(2254, 2) SSD anchor centres in [0, 1] (mediapipe's SsdAnchorsCalculator settings of the
    pose detector: strides 8, 16, 32, 32, 32, two anchors per layer and cell, fixed size; layers
    of one stride share the grid)."""
    strides = [8, 16, 32, 32, 32]
    out, i = [], 0
    while i < len(strides):
        j = i
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
        n = _DET_SIZE // strides[i]
        per_cell = 2 * (j - i)
        ys, xs = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
        cells = np.stack([xs.ravel(), ys.ravel()], 1)
        out.append(np.repeat(cells, per_cell, axis=0))
        i = j
    return np.concatenate(out).astype(np.float64)


@dataclass(frozen=True)
class Roi:
    """A rotated square region: centre (px, pixel-centre convention), side (px), rotation (rad,
    mediapipe's: the person's up direction turned to the image's)."""

    cx: float
    cy: float
    size: float
    rotation: float

    def _affine(self, side: int, shift: float) -> np.ndarray:
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        R = np.array([[c, -s], [s, c]]) * (self.size / side)
        offset = np.array([self.cx, self.cy]) + shift + R @ np.array([-side / 2, -side / 2])
        return np.concatenate([R, offset[:, None]], 1)

    def crop_to_image(self, side: int) -> np.ndarray:
        """(2, 3) affine: pixel (u, v) of the ``side`` x ``side`` crop -> the image pixel it
        samples (mediapipe's convention: the ROI's corners, as pixel edges, go to the crop's
        corner pixels' centres)."""
        return self._affine(side, 0.5)

    def to_image(self, side: int) -> np.ndarray:
        """(2, 3) affine: the model's output coordinates over the crop (0..side across it) ->
        image pixels (pixel-centre convention)."""
        return self._affine(side, 0.0)

    @classmethod
    def from_points(cls, centre, edge, scale: float = 1.25) -> "Roi":
        """mediapipe's ROI from two keypoints (px): the hip centre and a point on the circle round
        the body; rotation turns centre -> edge to point up, side = 2 |edge - centre| * scale."""
        (x0, y0), (x1, y1) = np.asarray(centre, np.float64), np.asarray(edge, np.float64)
        rotation = np.pi / 2 - np.arctan2(-(y1 - y0), x1 - x0)
        rotation = rotation - 2 * np.pi * np.floor((rotation + np.pi) / (2 * np.pi))
        return cls(float(x0), float(y0), float(2 * np.hypot(x1 - x0, y1 - y0) * scale), float(rotation))

    def scaled(self, k: float, ox: float = 0.0, oy: float = 0.0) -> "Roi":
        """This ROI in an image where this one's pixel p lies at (p + 0.5) k - 0.5 + o (a resized
        or cropped copy's pixels -> the frame's: k = frame px per image px)."""
        return Roi((self.cx + 0.5) * k - 0.5 + ox, (self.cy + 0.5) * k - 0.5 + oy, self.size * k, self.rotation)


@dataclass
class Pose:
    """One person found by the landmark model."""

    xy: np.ndarray  #: (33, 2) float32 px
    visibility: np.ndarray  #: (33,) float32 in [0, 1]
    world: np.ndarray  #: (33, 3) float32 metres, hip-centred, camera axes
    presence: float  #: the model's pose flag in [0, 1]
    next_roi: Roi  #: this person's ROI for the next frame (from the auxiliary landmarks)
    roi: Roi  #: the ROI the landmarks were found in
    mask: np.ndarray | None = None  #: (256, 256) float32 in [0, 1] over the ROI's crop, or None


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80, 80)))


class BlazePose:
    """The detector and the landmark model, one interpreter each (not shared between threads).

    threads : the interpreters' threads (XNNPACK)
    min_detection : detector score threshold; min_presence : the landmark model's pose flag below
    which a ROI holds nobody.
    """

    def __init__(self, threads: int = 1, min_detection: float = 0.3, min_presence: float = 0.3,
                 landmark_model=None):
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError as exc:
            raise AnthroTAPError("ai-edge-litert is not installed; run scripts/setup.sh") from exc
        detector, landmarks = model_files(landmark_model)
        self.min_detection, self.min_presence = float(min_detection), float(min_presence)
        self._det = Interpreter(model_path=str(detector), num_threads=int(threads))
        try:
            self._lmk = Interpreter(model_path=str(landmarks), num_threads=int(threads))
        except (ValueError, RuntimeError) as exc:
            raise InputError(f"{landmarks}: not a TFLite model that LiteRT can load ({exc})") from None
        for it in (self._det, self._lmk):
            it.allocate_tensors()
        self._det_in = self._det.get_input_details()[0]["index"]
        self._lmk_in = _landmark_input(self._lmk, landmarks)
        det_out = {d["name"]: d["index"] for d in self._det.get_output_details()}
        lmk_out = {d["name"]: (d["index"], tuple(int(v) for v in d["shape"])) for d in self._lmk.get_output_details()}
        if any(lmk_out.get(name, (None, None))[1] != shape for name, shape in _LMK_OUTPUTS):
            raise InputError(f"{landmarks}: not a BlazePose landmark model: outputs "
                             f"{sorted((k, v[1]) for k, v in lmk_out.items())}, expected {list(_LMK_OUTPUTS)}")
        self._det_boxes, self._det_scores = det_out["Identity"], det_out["Identity_1"]
        self._lmk_ids = [lmk_out[name][0] for name, _ in _LMK_OUTPUTS]
        self._anchors = _anchors()

    # -- detector ---------------------------------------------------------------------------
    def detect(self, image: np.ndarray) -> list[tuple[Roi, float]]:
        """People in ``image`` (H, W, 3) uint8 RGB by the person detector alone.

        Returns [(roi, score)], best first: the ROI the landmark model is run on.
        """
        H, W = image.shape[:2]
        L = float(max(H, W))  # letterbox: the whole image in a square of its long side
        whole = Roi((W - 1) / 2, (H - 1) / 2, L, 0.0)
        tensor = cv2.warpAffine(image, whole.crop_to_image(_DET_SIZE), (_DET_SIZE, _DET_SIZE),
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=0)
        x = tensor.astype(np.float32)[None] / 127.5 - 1.0
        self._det.set_tensor(self._det_in, x)
        self._det.invoke()
        raw = self._det.get_tensor(self._det_boxes)[0].astype(np.float64)
        score = _sigmoid(np.clip(self._det.get_tensor(self._det_scores)[0, :, 0].astype(np.float64), -100, 100))
        keep = np.flatnonzero(score >= self.min_detection)
        if not len(keep):
            return []
        a = self._anchors[keep]
        r = raw[keep] / _DET_SIZE
        cx, cy = r[:, 0] + a[:, 0], r[:, 1] + a[:, 1]
        boxes = np.stack([cx - r[:, 2] / 2, cy - r[:, 3] / 2, cx + r[:, 2] / 2, cy + r[:, 3] / 2], 1)
        kps = r[:, 4:12].reshape(-1, 4, 2) + a[:, None, :]
        found = _weighted_nms(boxes, kps, score[keep], 0.3)
        A = whole.to_image(_DET_SIZE)  # tensor coordinates -> image pixels (letterbox removed)
        out = []
        for _, kp, sc in found:
            px = (kp * _DET_SIZE) @ A[:, :2].T + A[:, 2]
            out.append((Roi.from_points(px[0], px[1]), float(sc)))
        return out

    # -- landmark model ---------------------------------------------------------------------
    def landmarks(self, image: np.ndarray, roi: Roi, mask: bool = False) -> Pose | None:
        """The landmark model on ``roi`` of ``image`` (H, W, 3) uint8 RGB; None when its pose
        flag is under ``min_presence``. ``mask``: also keep the segmentation mask."""
        # mediapipe's landmark input: bilinear, edges replicated (checked: 0.06 px median from its output)
        crop = cv2.warpAffine(image, roi.crop_to_image(_LMK_SIZE), (_LMK_SIZE, _LMK_SIZE),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        self._lmk.set_tensor(self._lmk_in, crop.astype(np.float32)[None] / 255.0)
        self._lmk.invoke()
        lm_raw, flag, seg, heat, world_raw = (self._lmk.get_tensor(i)[0] for i in self._lmk_ids)
        presence = float(np.asarray(flag).ravel()[0])
        if not presence >= self.min_presence:
            return None
        lm = np.asarray(lm_raw, np.float64).reshape(_N_ALL, 5)
        uv = _refine(lm[:, :2] / _LMK_SIZE, np.asarray(heat)) * _LMK_SIZE
        A = roi.to_image(_LMK_SIZE)
        xy = uv @ A[:, :2].T + A[:, 2]
        vis = _sigmoid(lm[:, 3]).astype(np.float32)
        c, s = np.cos(roi.rotation), np.sin(roi.rotation)
        wr = np.asarray(world_raw, np.float64).reshape(_N_ALL, 3)
        world = np.stack([c * wr[:, 0] - s * wr[:, 1], s * wr[:, 0] + c * wr[:, 1], wr[:, 2]], 1)
        return Pose(xy[:33].astype(np.float32), np.clip(vis[:33], 0, 1), world[:33].astype(np.float32), presence,
                    Roi.from_points(xy[33], xy[34]), roi,
                    _sigmoid(np.asarray(seg, np.float32)[..., 0]) if mask else None)

    def find(self, image: np.ndarray, max_people: int = 6, mask: bool = False) -> list[Pose]:
        """Detector then landmark model on each of its ROIs (mediapipe's IMAGE mode)."""
        out = []
        for roi, _ in self.detect(image)[:max_people]:
            pose = self.landmarks(image, roi, mask)
            if pose is not None:
                out.append(pose)
        return out


def _refine(uv: np.ndarray, heat: np.ndarray, kernel: int = 7, min_conf: float = 0.5) -> np.ndarray:
    """Landmarks (N, 2) in [0, 1] of the crop moved to the confidence-weighted centre of the
    model's heatmap (hm, hm, N) around them (mediapipe's RefineLandmarksFromHeatmapCalculator:
    a kernel x kernel window at the truncated heatmap cell, sigmoid confidences, only where the
    window's best confidence reaches ``min_conf``). All landmarks at once; window cells outside
    the heatmap weigh nothing."""
    hm = heat.shape[0]
    off = (kernel - 1) // 2
    out = uv.copy()
    cells = np.trunc(uv * hm).astype(np.int64)  # C++ float -> int truncation, as mediapipe's
    idx = np.flatnonzero(((cells >= 0) & (cells < hm)).all(1))
    if not len(idx):
        return out
    steps = np.arange(-off, off + 1)
    cols, rows = cells[idx, :1] + steps, cells[idx, 1:] + steps  # (n, kernel) each
    valid = ((rows >= 0) & (rows < hm))[:, :, None] & ((cols >= 0) & (cols < hm))[:, None, :]
    values = heat[np.clip(rows, 0, hm - 1)[:, :, None], np.clip(cols, 0, hm - 1)[:, None, :], idx[:, None, None]]
    w = np.where(valid, _sigmoid(values.astype(np.float64)), 0.0)  # (n, rows, cols)
    total = w.sum((1, 2))
    good = (w.max((1, 2)) >= min_conf) & (total > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = (w.sum(1) * cols).sum(1) / total / hm
        y = (w.sum(2) * rows).sum(1) / total / hm
    out[idx[good], 0], out[idx[good], 1] = x[good], y[good]
    return out


def _weighted_nms(boxes, kps, scores, threshold: float):
    """mediapipe's weighted non-maximum suppression: detections overlapping the best remaining
    one by IoU > threshold are averaged into it, weighted by score. Returns [(box, kps, score)]."""
    order = list(np.argsort(-scores, kind="stable"))
    out = []
    area = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    while order:
        i = order[0]
        ix0 = np.maximum(boxes[i, 0], boxes[order, 0])
        iy0 = np.maximum(boxes[i, 1], boxes[order, 1])
        ix1 = np.minimum(boxes[i, 2], boxes[order, 2])
        iy1 = np.minimum(boxes[i, 3], boxes[order, 3])
        inter = np.clip(ix1 - ix0, 0, None) * np.clip(iy1 - iy0, 0, None)
        iou = inter / np.maximum(area[i] + area[order] - inter, 1e-12)
        group = [order[k] for k in range(len(order)) if iou[k] > threshold]
        rest = [order[k] for k in range(len(order)) if not iou[k] > threshold]
        w = scores[group]
        out.append(((boxes[group] * w[:, None]).sum(0) / w.sum(), (kps[group] * w[:, None, None]).sum(0) / w.sum(),
                    float(scores[i])))
        order = rest
    return out
