"""Seconds of the default mesh-recovery steps (LiteRT detection, crop re-runs, fitting) on the
Sports2D clip, 120 frames at 640x360, warm process, one run; prints one JSON line. For an old/new
comparison on one machine, run it alternately with PYTHONPATH set to each checkout (its data/samples
must exist there) and take medians:

    PYTHONPATH=. .venv/bin/python bench/mesh_steps.py new
    PYTHONPATH=/tmp/old_checkout .venv/bin/python bench/mesh_steps.py old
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


def main() -> None:
    frames, fps = read_frames(ROOT / "data/samples/sports2d_demo.mp4", DecodeConfig(max_side=640, max_frames=120))
    K = Intrinsics.default(frames.shape[2], frames.shape[1])
    body = load_body_model()
    config, pool = DetectionConfig(), mask_pool()
    t0 = time.perf_counter()
    det = detect_people(frames, fps, config, pool)
    t_det = time.perf_counter() - t0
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
                      "person_frames": int(tracks.observed.sum())}))


if __name__ == "__main__":
    main()
