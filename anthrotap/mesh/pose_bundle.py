"""The multi-person BlazePose ``.task`` bundle, built locally from files inside the mediapipe wheel.

The mediapipe wheel ships the BlazePose detector and the full landmark model as bare tflite
files (no download needed), but the Tasks API ``PoseLandmarker`` (the only mediapipe API that
finds several people) wants a ``.task`` zip whose models carry normalisation metadata. This
module adds that metadata with mediapipe's own metadata writer (detector: mean = std = 127.5;
landmark model: mean 0, std 255) and zips the two models. Built once at set-up.
"""

import os
import tempfile
import zipfile
from pathlib import Path

from ..errors import AnthroTAPError

__all__ = ["default_bundle_path", "build_pose_bundle", "ensure_pose_bundle"]

_PROJECT_ROOT = Path(__file__).resolve().parent.parent


def default_bundle_path() -> Path:
    """``$ANTHROTAP_POSE_BUNDLE`` or ``<project>/.cache/mediapipe/pose_landmarker_full_multi.task``."""
    env = os.environ.get("ANTHROTAP_POSE_BUNDLE")
    return Path(env) if env else _PROJECT_ROOT / ".cache" / "mediapipe" / "pose_landmarker_full_multi.task"


def _with_metadata(path: Path, mean: float, std: float, name: str) -> bytes:
    from mediapipe.tasks.python.metadata.metadata_writers import metadata_writer, writer_utils

    model = bytearray(path.read_bytes())
    writer = metadata_writer.MetadataWriter.create(model).add_general_info(name)
    writer.add_image_input(norm_mean=[mean], norm_std=[std])
    for i in range(len(writer_utils.get_output_tensor_types(model))):
        writer.add_feature_output(name=f"output_{i}")
    with_metadata, _ = writer.populate()
    return bytes(with_metadata)


def build_pose_bundle(path: Path | None = None) -> Path:
    """Write the bundle to ``path`` (default :func:`default_bundle_path`) atomically; return it."""
    try:
        import mediapipe
    except ImportError as exc:
        raise AnthroTAPError("mediapipe is not installed; run scripts/setup.sh") from exc
    modules = Path(mediapipe.__file__).parent / "modules"
    detector = modules / "pose_detection" / "pose_detection.tflite"
    landmarks = modules / "pose_landmark" / "pose_landmark_full.tflite"
    for file in (detector, landmarks):
        if not file.is_file():
            raise AnthroTAPError(f"{file}: missing from the mediapipe package (need mediapipe 0.10.14)")
    path = Path(path or default_bundle_path())
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".part")
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as bundle:
            bundle.writestr("pose_detector.tflite", _with_metadata(detector, 127.5, 127.5, "pose_detector"))
            bundle.writestr("pose_landmarks_detector.tflite",
                            _with_metadata(landmarks, 0.0, 255.0, "pose_landmarks_detector"))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def ensure_pose_bundle(path: Path | None = None) -> Path:
    """Return the bundle path, building it first if it does not exist yet."""
    path = Path(path or default_bundle_path())
    return path if path.is_file() else build_pose_bundle(path)
