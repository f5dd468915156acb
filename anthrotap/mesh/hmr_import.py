"""Precomputed human-mesh-recovery results: one documented ``.npz`` schema and converters.

Schema (``anthrotap-hmr-v1``; one row per person and frame, plain arrays, no pickles):

====================  ===============  =====================================================
key                   shape / dtype    meaning
====================  ===============  =====================================================
``format``            str              ``"anthrotap-hmr-v1"``
``body_model``        str              ``"smpl"`` (needs a model file) or ``"anny"``
``image_size``        (2,) int         height, width of the frames the results refer to
``intrinsics``        (4,) float       fx, fy, cx, cy in pixels of ``image_size``, pixel
                                       centres at integer coordinates
``frame``             (R,) int         frame index, 0-based
``person``            (R,) int         person (track) id, stable over time
``betas``             (R, S) float     shape: SMPL betas (S = 10) or Anny phenotype (S = 6);
                                       the per-person median is used (shape is per person)
``global_orient``     (R, 3) float     axis-angle, camera frame
``body_pose``         (R, J, 3) float  axis-angle per joint: SMPL J = 23; Anny J = 104
``transl``            (R, 3) float     metres, camera frame (x right, y down, z forward)
====================  ===============  =====================================================

Converters write this schema from 4D-Humans / PHALP ``.pkl`` results and from the tensors of
the TokenHMR / 4D-Humans demo (see SPEC for their camera conventions). Pickle files are code:
:func:`read_pickle` refuses them unless ``trust=True``.
"""

import io
import pickle
from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["HMR_FORMAT", "HmrResults", "load_hmr_npz", "save_hmr_npz", "read_pickle", "convert_phalp",
           "convert_tokenhmr", "rotmat_to_rotvec"]

HMR_FORMAT = "anthrotap-hmr-v1"
_POSE_JOINTS = {"smpl": 23, "anny": 104}
_SHAPE_SIZE = {"smpl": 10, "anny": 6}


class HmrResults(dict):
    """The schema's arrays (a dict) after validation; ``source`` names the file they came from."""

    source: str = "<hmr results>"


def rotmat_to_rotvec(R) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle."""
    import roma
    import torch

    return roma.rotmat_to_rotvec(torch.as_tensor(np.asarray(R, np.float64))).numpy()


def _fail(path, problem: str):
    raise InputError(f"{path}: {problem}")


def validate(arrays: dict, path="<hmr results>") -> HmrResults:
    """Check a schema dict: keys, shapes, finiteness, ranges, duplicates. Raises InputError."""
    required = ("format", "body_model", "image_size", "intrinsics", "frame", "person", "betas", "global_orient",
                "body_pose", "transl")
    missing = [k for k in required if k not in arrays]
    if missing:
        _fail(path, f"missing keys {missing} (schema {HMR_FORMAT})")
    out = HmrResults()
    out.source = str(path)
    if str(arrays["format"]) != HMR_FORMAT:
        _fail(path, f"format is {str(arrays['format'])!r}, expected {HMR_FORMAT!r}")
    model = str(arrays["body_model"])
    if model not in _POSE_JOINTS:
        _fail(path, f"body_model is {model!r}, expected one of {sorted(_POSE_JOINTS)}")
    out["format"], out["body_model"] = HMR_FORMAT, model
    size = np.asarray(arrays["image_size"])
    if size.shape != (2,) or not np.issubdtype(size.dtype, np.number) or (size <= 0).any():
        _fail(path, f"image_size must be (2,) positive height, width; got {size!r}")
    out["image_size"] = size.astype(np.int64)
    K = np.asarray(arrays["intrinsics"], np.float64)
    if K.shape != (4,) or not np.isfinite(K).all() or K[0] <= 0 or K[1] <= 0:
        _fail(path, f"intrinsics must be (4,) finite fx, fy, cx, cy with fx, fy > 0; got {K!r}")
    out["intrinsics"] = K
    frame = np.asarray(arrays["frame"])
    R = frame.shape[0] if frame.ndim == 1 else -1
    if R < 0 or not np.issubdtype(frame.dtype, np.integer) or (frame < 0).any():
        _fail(path, f"frame must be (R,) non-negative integers; got shape {frame.shape} dtype {frame.dtype}")
    person = np.asarray(arrays["person"])
    if person.shape != (R,) or not np.issubdtype(person.dtype, np.integer):
        _fail(path, f"person must be (R,) = ({R},) integers; got shape {person.shape} dtype {person.dtype}")
    out["frame"], out["person"] = frame.astype(np.int64), person.astype(np.int64)
    J, S = _POSE_JOINTS[model], _SHAPE_SIZE[model]
    shapes = {"betas": (R, None), "global_orient": (R, 3), "body_pose": (R, J, 3), "transl": (R, 3)}
    for key, shape in shapes.items():
        a = np.asarray(arrays[key])
        if key == "body_pose" and a.shape == (R, J * 3):
            a = a.reshape(R, J, 3)
        if a.ndim != len(shape) or any(s is not None and s != g for s, g in zip(shape, a.shape)):
            _fail(path, f"{key} has shape {a.shape}, expected {tuple('S' if s is None else s for s in shape)}")
        if not np.issubdtype(a.dtype, np.number) or not np.isfinite(a).all():
            bad = int((~np.isfinite(a.astype(np.float64))).sum()) if np.issubdtype(a.dtype, np.number) else "all"
            _fail(path, f"{key} contains NaN or infinite values ({bad} entries)")
        out[key] = a.astype(np.float32)
    if model == "anny" and out["betas"].shape[1] != S:
        _fail(path, f"betas for anny must be the 6 phenotype values, got {out['betas'].shape[1]}")
    if model == "anny" and ((out["betas"] < 0) | (out["betas"] > 1)).any():
        _fail(path, "betas for anny (phenotype) must lie in [0, 1]")
    if (out["transl"][:, 2] <= 0).any():
        _fail(path, f"transl z must be positive (in front of the camera); {(out['transl'][:, 2] <= 0).sum()} rows are not")
    pairs = out["person"] * (out["frame"].max(initial=0) + 1) + out["frame"]
    if len(np.unique(pairs)) != R:
        _fail(path, "duplicate (person, frame) rows")
    return out


def load_hmr_npz(path) -> HmrResults:
    """Read and validate a schema ``.npz`` (no pickles allowed)."""
    path = Path(path)
    if not path.is_file():
        _fail(path, "precomputed HMR file not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (ValueError, OSError, EOFError) as exc:
        _fail(path, f"not a readable plain-array .npz ({exc})")
    return validate(arrays, path)


def save_hmr_npz(path, results: dict) -> Path:
    """Validate and write a schema ``.npz``."""
    checked = validate(results, path)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(v) for k, v in checked.items()})
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    return path


def read_pickle(path, trust: bool = False):
    """Load a pickle (or joblib) file only when the user vouches for it: unpickling runs code."""
    path = Path(path)
    if not trust:
        _fail(path, "refusing to unpickle: pickle files can run code; pass trust=True (CLI: --trust-pickle) "
                    "only for files you made or trust")
    if not path.is_file():
        _fail(path, "file not found")
    try:
        import joblib

        return joblib.load(path)
    except ImportError:
        with open(path, "rb") as f:
            return pickle.load(f)


def _rotvec(a) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return rotmat_to_rotvec(a) if a.shape[-2:] == (3, 3) else a


def convert_phalp(results: dict, image_size_hw: tuple[int, int]) -> HmrResults:
    """4D-Humans / PHALP tracking results (the ``.pkl`` dict: frame key -> per-frame dict) -> schema.

    Per frame the lists ``tid``, ``smpl`` (dicts with ``global_orient`` (1, 3, 3), ``body_pose``
    (23, 3, 3), ``betas`` (10,)) and ``camera`` ((3,) translation in PHALP's padded 256 px frame,
    f = 5000) are read; entries with ``tracked_time`` > 0 (not detected in that frame) are skipped.
    Frames are numbered in the sorted order of their keys. The padded-square camera becomes the
    real image's intrinsics: f = 5000 * S / 256, c = 128 * S / 256 - pad - 0.5 with S = max(H, W).
    """
    H, W = image_size_hw
    S = max(H, W)
    f = 5000.0 * S / 256.0
    cx = 128.0 * S / 256.0 - (S - W) / 2.0 - 0.5
    cy = 128.0 * S / 256.0 - (S - H) / 2.0 - 0.5
    rows = {k: [] for k in ("frame", "person", "betas", "global_orient", "body_pose", "transl")}
    for t, key in enumerate(sorted(results)):
        entry = results[key]
        tids = list(entry.get("tid", entry.get("tracked_ids", [])))
        times = list(entry.get("tracked_time", [0] * len(tids)))
        for i, tid in enumerate(tids):
            if i < len(times) and times[i] > 0:
                continue
            smpl = entry["smpl"][i]
            rows["frame"].append(t)
            rows["person"].append(int(tid))
            rows["betas"].append(np.asarray(smpl["betas"], np.float64).reshape(-1)[:10])
            rows["global_orient"].append(_rotvec(smpl["global_orient"]).reshape(3))
            rows["body_pose"].append(_rotvec(smpl["body_pose"]).reshape(23, 3))
            rows["transl"].append(np.asarray(entry["camera"][i], np.float64).reshape(3))
    return _schema(rows, (H, W), (f, f, cx, cy))


def convert_tokenhmr(outputs: dict) -> HmrResults:
    """TokenHMR / 4D-Humans demo tensors (one row per detection) -> schema.

    Keys: ``frame`` (R,), ``person`` (R,), ``pred_cam`` (R, 3) weak-perspective (s, tx, ty) of
    the crop, ``box_center`` (R, 2) and ``box_size`` (R,) pixels, ``img_size`` (2,) or (R, 2) as
    (width, height), ``global_orient`` (R, 1, 3, 3) or (R, 3), ``body_pose`` (R, 23, 3, 3) or
    (R, 23, 3), ``betas`` (R, 10). Their full-image camera: f = 5000 / 256 * max(H, W), principal
    point at the image centre, translation tz = 2 f / (box_size * s), tx = t_x + 2 (c_x - W/2) /
    (box_size * s) (likewise y).
    """
    img = np.asarray(outputs["img_size"], np.float64).reshape(-1, 2)[0]
    W, H = img
    f = 5000.0 / 256.0 * max(H, W)
    cam = np.asarray(outputs["pred_cam"], np.float64)
    centre = np.asarray(outputs["box_center"], np.float64)
    size = np.asarray(outputs["box_size"], np.float64).reshape(-1)
    bs = size * cam[:, 0] + 1e-9
    transl = np.stack([cam[:, 1] + 2 * (centre[:, 0] - W / 2) / bs,
                       cam[:, 2] + 2 * (centre[:, 1] - H / 2) / bs, 2 * f / bs], -1)
    R = len(cam)
    rows = {"frame": np.asarray(outputs["frame"]), "person": np.asarray(outputs["person"]),
            "betas": np.asarray(outputs["betas"], np.float64).reshape(R, -1)[:, :10],
            "global_orient": _rotvec(outputs["global_orient"]).reshape(R, 3),
            "body_pose": _rotvec(outputs["body_pose"]).reshape(R, 23, 3), "transl": transl}
    return _schema(rows, (int(H), int(W)), (f, f, W / 2 - 0.5, H / 2 - 0.5))


def _schema(rows: dict, size_hw, intrinsics) -> HmrResults:
    arrays = {"format": HMR_FORMAT, "body_model": "smpl", "image_size": np.asarray(size_hw, np.int64),
              "intrinsics": np.asarray(intrinsics, np.float64)}
    n = len(rows["frame"])
    for key, value in rows.items():
        a = np.asarray(value)
        arrays[key] = a.astype(np.int64) if key in ("frame", "person") else a.astype(np.float32)
        if n == 0 and key not in ("frame", "person"):
            arrays[key] = np.zeros((0,) + {"betas": (10,), "global_orient": (3,), "body_pose": (23, 3),
                                           "transl": (3,)}[key], np.float32)
    return validate(arrays, "<converted results>")
