"""BlazePose on the LiteRT interpreter (anthrotap.mesh.blazepose) against mediapipe's own graphs,
the independent implementation of the same pre- and post-processing, on real and rendered frames."""

import numpy as np
import pytest

from anthrotap.mesh import detect as D
from anthrotap.mesh.blazepose import BlazePose, Roi
from anthrotap.synth import SceneConfig, generate_scene, render_scene
from anthrotap.video import DecodeConfig, read_frames


@pytest.fixture(scope="module")
def images(body, sample_video):
    scene = generate_scene(SceneConfig(n_people=1, n_frames=12, seed=2), body)
    rendered = render_scene(scene, body.rest_vertices, style="person")[::3]
    real, _ = read_frames(sample_video, DecodeConfig(max_side=640, max_frames=60))
    return [np.ascontiguousarray(f) for f in list(rendered) + list(real[::3])]


def _mp_detections(images):
    detector = D._pose_detector(0.3)
    try:
        out = []
        for img in images:
            H, W = img.shape[:2]
            found = detector.process(img).detections or []
            out.append([(d.score[0], np.array([[k.x * W - 0.5, k.y * H - 0.5] for k in d.location_data.relative_keypoints]))
                        for d in found])
        return out
    finally:
        detector.close()


def test_landmarks_match_mediapipe(images):
    """Given the ROI mediapipe's detector gives, the landmark model's pre- and post-processing
    (rotated crop, heatmap refinement, projection back, world rotation) agree with mediapipe's
    PoseLandmarker on the same image."""
    bp = BlazePose(threads=1, min_presence=0.0)
    D._import_mediapipe()
    errors, world, vis, compared = [], [], [], 0
    with D._landmarker(D.DetectionConfig(), video_mode=False, num_poses=1) as landmarker:
        for img, dets in zip(images, _mp_detections(images)):
            H, W = img.shape[:2]
            want = D._people(landmarker.detect(D._mp_image(img)), np.array([W, H], np.float64), np.zeros(2))
            if not want or not dets:
                continue
            best = max(dets, key=lambda d: d[0])[1]  # mediapipe's landmarker takes its best detection
            got = bp.landmarks(img, Roi.from_points(best[0], best[1]))
            assert got is not None
            compared += 1
            errors.append(np.median(np.linalg.norm(got.xy - want[0][0], axis=1)))
            world.append(np.abs(got.world - want[0][2]).max())
            vis.append(np.abs(got.visibility - want[0][1]).max())
    assert compared >= 8, compared
    # measured: median 0.11 px over 14 frames, 12 of them under 0.6 px (one backlit real frame, where
    # the model is unstable, 2.5 px); a crop 0.5 px off, or a zero border instead of replicated
    # edges, gives 0.33-2.6 px medians on the rendered frames
    assert np.median(errors) < 0.2 and np.mean(np.array(errors) < 0.6) >= 0.8, np.round(errors, 3)
    # world landmarks (m) and visibility: medians 0.005 m and 0.007, the unstable frame 0.12 m / 0.23;
    # on another CPU of this workplace (2026-12-17, the same wheels) the world median was 0.0101 m:
    # the two runtimes' XNNPACK kernels round differently there
    assert np.median(world) < 0.015 and np.median(vis) < 0.02, (np.round(world, 4), np.round(vis, 4))


def test_detector_matches_mediapipe(images):
    """The person detector (letterbox, anchors, box decoding, weighted NMS) finds the people
    mediapipe's detector graph finds, at the same hips and circle, with the same score."""
    bp = BlazePose(threads=1, min_detection=0.3)
    matched, total = [], 0
    for img, dets in zip(images, _mp_detections(images)):
        mine = bp.detect(img)
        for score, kp in dets:
            total += 1
            want = Roi.from_points(kp[0], kp[1])
            d = [np.hypot(r.cx - want.cx, r.cy - want.cy) for r, _ in mine]
            if d and min(d) < 5:
                r, s = mine[int(np.argmin(d))]
                matched.append((min(d), abs(r.size - want.size) / want.size, abs(s - score)))
    # measured: 39 of 41 (the other two score near the 0.3 threshold)
    assert total >= 10 and len(matched) >= 0.9 * total, (len(matched), total)
    hip, size, score = np.array(matched).T
    # measured: hips median 0.7 px off, circle size median 0.3%, score median 0.005 (the letterbox
    # resampling differs slightly; on one real frame weighted NMS merges differently: size 60% off)
    assert np.median(hip) < 1.5 and np.median(size) < 0.02 and np.median(score) < 0.02, \
        (np.round(hip, 2), np.round(size, 3), np.round(score, 3))


def test_litert_pass_follows_rendered_person(body):
    """runtime='litert': the one-pass detection finds the rendered person in every frame, its
    landmark box on the body drawn by the renderer's vertices (projected here with the scene's
    own pinhole, not the pipeline's)."""
    from anthrotap.mesh.boxes import box_iou, keypoint_boxes
    from anthrotap.mesh.silhouette import mask_pool

    scene = generate_scene(SceneConfig(n_people=1, n_frames=16, seed=2, fps=10), body)
    video = render_scene(scene, body.rest_vertices, style="person")
    pool = mask_pool()
    det = D.detect_people(video, scene.config.fps, D.DetectionConfig(runtime="litert"), pool)
    K = scene.intrinsics
    ious = []
    for t in range(16):
        assert det.count[t] >= 1, t
        v = scene.vertices[0, t]
        x = K.fx * v[:, 0] / v[:, 2] + K.cx
        y = K.fy * v[:, 1] / v[:, 2] + K.cy
        truth = np.array([x.min(), y.min(), x.max(), y.max()])
        boxes = [keypoint_boxes(det.keypoints[t, m], det.confidence[t, m]) for m in range(det.count[t])]
        ious.append(max(box_iou(b, truth) for b in boxes))
        assert pool.best(t, boxes[int(np.argmax([box_iou(b, truth) for b in boxes]))], 0.5) is not None, t
    # landmark boxes (joints) sit inside the vertex box: measured IoU median ~0.75
    assert np.median(ious) > 0.6 and min(ious) > 0.4, np.round(ious, 2)


def test_a_landmark_model_file_of_ones_own_is_used_and_checked(images, tmp_path):
    """``detection.landmark_model_path``: a landmark model given as a file (here the wheel's own
    model copied elsewhere, a real model) is the one that runs: the same landmarks as the
    default. A file that is not a BlazePose landmark model (the detector, bytes that are no
    model, a missing file) fails at load, naming the file and what is wrong."""
    import shutil

    from anthrotap.errors import InputError
    from anthrotap.mesh.blazepose import model_files

    detector, full = model_files()
    mine = tmp_path / "my_landmarks.tflite"
    shutil.copyfile(full, mine)
    assert model_files(mine) == (detector, mine)
    default = D._litert(D.DetectionConfig(), threads=1)
    given = D._litert(D.DetectionConfig(landmark_model_path=mine), threads=1)
    found = 0
    for img in images[-4:]:  # real Sports2D frames
        a, b = default.find(img, 2), given.find(img, 2)
        assert len(a) == len(b)
        for p, q in zip(a, b):
            np.testing.assert_array_equal(p.xy, q.xy)
        found += len(a)
    assert found >= 2
    with pytest.raises(InputError, match=r"pose_detection\.tflite: not a BlazePose landmark model"):
        BlazePose(landmark_model=detector)
    junk = tmp_path / "junk.tflite"
    junk.write_bytes(b"not a model" * 100)
    with pytest.raises(InputError, match=r"junk\.tflite: not a TFLite model"):
        BlazePose(landmark_model=junk)
    with pytest.raises(InputError, match=r"missing\.tflite: the landmark model named by detection.landmark_model_path"):
        BlazePose(landmark_model=tmp_path / "missing.tflite")
    with pytest.raises(ValueError, match="LiteRT runtime only"):
        D.DetectionConfig(runtime="mediapipe", landmark_model_path=mine)
