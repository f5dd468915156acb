"""Seconds of the default mesh-recovery steps (LiteRT detection, crop re-runs, fitting) on the
Sports2D clip, 120 frames at 640x360, warm process, one run; prints one JSON line, with the number
and seconds of BlazePose's detector and landmark-model runs within detection. For an old/new
comparison on one machine, run it alternately with PYTHONPATH set to each checkout (its data/samples
must exist there) and take medians:

    PYTHONPATH=. .venv/bin/python bench/mesh_steps.py new
    PYTHONPATH=/tmp/old_checkout .venv/bin/python bench/mesh_steps.py old

A second argument sets DetectionConfig fields (JSON), e.g. one setting against the default in one
checkout: ``bench/mesh_steps.py gated '{"unchanged_below": 16}'``.
"""

import json
import os
import sys
import time
from pathlib import Path

from anthrotap.body import load_body_model
from anthrotap.camera import Intrinsics
from anthrotap.mesh.detect import DetectionConfig, detect_people
from anthrotap.mesh.fit import fit_people
from anthrotap.mesh.landmarks import BLAZEPOSE_TO_FIT
from anthrotap.mesh.orientation import repair_left_right
from anthrotap.mesh.recall import recover_missed
from anthrotap.mesh.reid import relink_tracks
from anthrotap.mesh.silhouette import mask_pool, person_silhouettes
from anthrotap.mesh.track import TrackingConfig, drop_short_tracks, track_people
from anthrotap.video import DecodeConfig, read_frames

#: the checkout under test: the first PYTHONPATH entry, else this file's repository
ROOT = Path(os.environ.get("PYTHONPATH", "").split(os.pathsep)[0] or Path(__file__).resolve().parent.parent)


def _count_model_runs() -> dict:
    """Count and time BlazePose's two model calls (the detector, the landmark model) from here on."""
    from anthrotap.mesh import blazepose

    stats = {}
    for name in ("detect", "landmarks"):
        original = getattr(blazepose.BlazePose, name)
        entry = stats[name] = [0, 0.0]

        def timed(self, *args, _original=original, _entry=entry, **kwargs):
            t0 = time.perf_counter()
            try:
                return _original(self, *args, **kwargs)
            finally:
                _entry[0] += 1
                _entry[1] += time.perf_counter() - t0

        setattr(blazepose.BlazePose, name, timed)
    return stats


def main() -> None:
    runs = _count_model_runs()
    frames, fps = read_frames(ROOT / "data/samples/sports2d_demo.mp4", DecodeConfig(max_side=640, max_frames=120))
    K = Intrinsics.default(frames.shape[2], frames.shape[1])
    body = load_body_model()
    config, pool = DetectionConfig(**(json.loads(sys.argv[2]) if len(sys.argv) > 2 else {})), mask_pool()
    t0 = time.perf_counter()
    det = detect_people(frames, fps, config, pool)
    t_det = time.perf_counter() - t0
    in_detection = {k: list(v) for k, v in runs.items()}
    tracks = track_people(det, TrackingConfig(min_track_frames=2))
    t0 = time.perf_counter()
    tracks, _ = recover_missed(frames, tracks, config, None, pool)
    t_crop = time.perf_counter() - t0
    tracks, _ = relink_tracks(frames, tracks)
    tracks = drop_short_tracks(tracks, 10, TrackingConfig().min_height_px)
    tracks, _ = repair_left_right(tracks)
    sil = person_silhouettes(frames, tracks, None, None, pool)
    sel = BLAZEPOSE_TO_FIT
    t0 = time.perf_counter()
    fit_people(tracks.keypoints[:, :, sel], tracks.confidence[:, :, sel], tracks.world[:, :, sel], tracks.observed,
               tracks.span, K, body, None, sil)
    t_fit = time.perf_counter() - t0
    print(json.dumps({"code": sys.argv[1] if len(sys.argv) > 1 else "", "detection_s": round(t_det, 2),
                      "crops_s": round(t_crop, 2), "fit_s": round(t_fit, 2),
                      "person_frames": int(tracks.observed.sum()),
                      "detection_model_runs": {k: {"n": n, "s": round(sec, 2)} for k, (n, sec) in in_detection.items()}}))


if __name__ == "__main__":
    main()
