"""mediapipe BlazePose through the locally built multi-person bundle, on the real Sports2D clip."""

import zipfile

import numpy as np
import pytest

from anthrotap.mesh.boxes import box_iou, keypoint_boxes
from anthrotap.mesh.detect import CropDetector, DetectionConfig, detect_people
from anthrotap.mesh.landmarks import BLAZEPOSE_NAMES
from anthrotap.mesh.pose_bundle import ensure_pose_bundle
from anthrotap.video import DecodeConfig, read_frames


@pytest.fixture(scope="module")
def clip(sample_video):
    frames, fps = read_frames(sample_video, DecodeConfig(max_side=640, max_frames=90))
    return frames[60:90], fps  # the walking person is in view here


@pytest.fixture(scope="module")
def detections(clip):
    frames, fps = clip
    return detect_people(frames, fps, DetectionConfig())


def test_bundle_holds_both_models_with_metadata():
    path = ensure_pose_bundle()
    with zipfile.ZipFile(path) as bundle:
        assert sorted(bundle.namelist()) == ["pose_detector.tflite", "pose_landmarks_detector.tflite"]
        assert b"pose_detector" in bundle.read("pose_detector.tflite")  # metadata name written in


def test_people_are_found_with_plausible_landmarks(clip, detections):
    frames, _ = clip
    T, H, W = frames.shape[:3]
    assert detections.keypoints.shape[1:] == (detections.keypoints.shape[1], 33, 2)
    assert (detections.count >= 1).mean() > 0.6  # the full-frame detector misses some frames (see docs)
    t = int(np.argmax(detections.count >= 1))
    kp, conf, world = detections.keypoints[t, 0], detections.confidence[t, 0], detections.world[t, 0]
    ok = conf > 0.5
    assert ok.sum() > 15
    assert (kp[ok, 0] > -5).all() and (kp[ok, 0] < W + 5).all() and (kp[ok, 1] < H + 5).all()
    hip = world[[BLAZEPOSE_NAMES.index("left_hip"), BLAZEPOSE_NAMES.index("right_hip")]].mean(0)
    assert np.linalg.norm(hip) < 0.1  # world landmarks are hip-centred
    sh = world[BLAZEPOSE_NAMES.index("left_shoulder")] - world[BLAZEPOSE_NAMES.index("left_hip")]
    assert 0.3 < np.linalg.norm(sh) < 0.8  # metres
    upright = []  # everyone in this clip stands: nose above ankles in nearly every confident detection
    for t in range(T):
        for m in range(int(detections.count[t])):
            if detections.confidence[t, m].mean() > 0.5:
                k = detections.keypoints[t, m]
                upright.append(k[BLAZEPOSE_NAMES.index("nose"), 1] < k[BLAZEPOSE_NAMES.index("left_ankle"), 1])
    assert len(upright) > 10 and np.mean(upright) > 0.8
    assert np.isnan(detections.keypoints[detections.count == 0]).all()


def test_crop_rerun_finds_the_person_again(clip, detections):
    frames, _ = clip
    t = int(np.argmax(detections.count >= 1))
    box = keypoint_boxes(detections.keypoints[t, 0], detections.confidence[t, 0])
    with CropDetector(frames) as crops:
        found = crops.detect(t, box)
        assert crops.detect(t, [-500, -500, -400, -400]) is None  # a box outside the frame
    assert found is not None
    assert box_iou(keypoint_boxes(found[0], found[1]), box) > 0.5


def test_threads_do_not_change_detections_or_crop_reruns(clip, monkeypatch):
    """The tile search beside the VIDEO pass and the parallel gap crops give the same results as
    one thread."""
    from anthrotap._process import THREADS_ENV
    from anthrotap.mesh.recall import recover_missed
    from anthrotap.mesh.track import track_people

    frames, fps = clip
    frames = frames[:40]
    for runtime in ("mediapipe", "litert"):  # LiteRT: the interpreters' thread count
        config = DetectionConfig(runtime=runtime)
        runs = []
        for threads in ("1", "2"):
            monkeypatch.setenv(THREADS_ENV, threads)
            det = detect_people(frames, fps, config)
            tracks, stats = recover_missed(frames, track_people(det), config)
            runs.append((det, tracks, stats))
        (d1, t1, s1), (d2, t2, s2) = runs
        np.testing.assert_array_equal(d1.count, d2.count)
        np.testing.assert_array_equal(d1.keypoints, d2.keypoints)
        np.testing.assert_array_equal(t1.observed, t2.observed)
        np.testing.assert_array_equal(t1.keypoints, t2.keypoints)
        # the mediapipe route leaves gaps the crops fill; the LiteRT pass tracks through these 40 frames
        assert s1 == s2 and (s1["crops"] > 0 or runtime == "litert")


def test_tile_detector_circles_lie_on_the_people(clip, detections):
    """BlazePose's detector alone on the tiles: each person circle it gives in a frame where the
    landmarker found someone is centred near that person's hips (within half the torso length
    of a landmarked person) and about body-sized."""
    from anthrotap.mesh.detect import _tile_detections, _tile_windows

    frames, fps = clip
    T, H, W = frames.shape[:3]
    config = DetectionConfig()
    searched = list(range(0, T, config.small_tile_every))
    circles = _tile_detections(frames, searched, _tile_windows(H, W, config.tile_levels), config)
    L, R = BLAZEPOSE_NAMES.index("left_hip"), BLAZEPOSE_NAMES.index("right_hip")
    S = BLAZEPOSE_NAMES.index("left_shoulder")
    near = []
    for t in searched:
        people = [m for m in range(int(detections.count[t])) if detections.confidence[t, m, [L, R, S]].min() > 0.5]
        for _, cx, cy, r in circles[t]:
            for m in people:
                kp = detections.keypoints[t, m]
                hip = kp[[L, R]].mean(0)
                torso = np.linalg.norm(kp[S] - kp[L])
                if np.hypot(cx - hip[0], cy - hip[1]) < 0.5 * torso:
                    near.append(r / torso)
    # measured: radius / torso median 1.7, 26 of 28 in 0.9-2.2 (the circle holds the whole body)
    near = np.array(near)
    assert len(near) >= 2 and 1 < np.median(near) < 3 and ((near > 0.5) & (near < 4)).mean() >= 0.85, np.round(near, 2)
    tiles_only = detect_people(frames[searched[0]:searched[0] + 1], fps, config)
    assert tiles_only.count[0] >= 1


def test_search_backoff_searches_less_and_keeps_the_people(clip, detections, monkeypatch):
    """With nobody new and nobody lost, the LiteRT pass doubles its search intervals (here up to
    4x): fewer detector runs on the real clip, mostly the same people found. Not free: in 7 of
    these 30 frames (measured) someone the fixed schedule finds is not found, which is why it is
    not the default (docs/mesh_recovery.md)."""
    from anthrotap.mesh import blazepose

    frames, fps = clip
    runs = []
    detect = blazepose.BlazePose.detect
    monkeypatch.setattr(blazepose.BlazePose, "detect", lambda self, image: runs.append(1) or detect(self, image))
    backed = detect_people(frames, fps, DetectionConfig(search_backoff=4))
    n_backed = len(runs)
    runs.clear()
    fixed = detect_people(frames, fps, DetectionConfig(search_backoff=1))
    assert n_backed < 0.6 * len(runs), (n_backed, len(runs))
    np.testing.assert_array_equal(fixed.count, detections.count)  # 1: the default schedule
    found = lambda d: [keypoint_boxes(d.keypoints[t, :d.count[t]], d.confidence[t, :d.count[t]]) for t in range(len(frames))]
    same = [len(a) == 0 or (len(b) and (box_iou(a[:, None], b[None]) > 0.5).any(1).all()) for a, b in zip(found(fixed), found(backed))]
    assert np.mean(same) >= 0.7, np.flatnonzero(~np.array(same))


@pytest.fixture(scope="module")
def newcomer(sample_video):
    """32 frames of a still, blurred Sports2D background; from frame 17 on, a walking person
    (cut from the real frame 60) stands in its top-left corner at 81 px tall, too small for the
    whole-frame detector (checked in the test): only the small tiles find them."""
    import cv2

    frames, _ = read_frames(sample_video, DecodeConfig(max_side=640, max_frames=61))
    frame = frames[60]
    person = cv2.resize(frame[190:352, 445:556], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    clip = np.repeat(cv2.GaussianBlur(frame, (0, 0), 40)[None], 32, 0)
    clip[17:, 40:40 + person.shape[0], 60:60 + person.shape[1]] = person
    return clip


def test_unchanged_tiles_are_not_searched_again_and_a_newcomer_still_is(newcomer, monkeypatch):
    """``unchanged_below``: tiles whose pixels stayed as at their last detector run are skipped,
    so on a still background the detector runs far less often, yet the person who steps into a
    tile is found in the same frame, with the same landmarks, as with every tile searched."""
    from anthrotap.mesh import blazepose

    alone = detect_people(newcomer[24:25], 30.0, DetectionConfig(tile_every=0, unchanged_below=0))
    assert alone.count[0] == 0  # the whole-frame detector alone misses them: the tiles must find them
    runs = []
    detect = blazepose.BlazePose.detect
    monkeypatch.setattr(blazepose.BlazePose, "detect", lambda self, image: runs.append(1) or detect(self, image))
    every = detect_people(newcomer, 30.0, DetectionConfig(unchanged_below=0))
    n_every = len(runs)
    runs.clear()
    gated = detect_people(newcomer, 30.0, DetectionConfig())  # the default: 16
    assert every.count[:17].sum() == 0 and every.count.sum() >= 4  # found (at the next small-tile frame, 24)
    np.testing.assert_array_equal(gated.count, every.count)
    np.testing.assert_array_equal(gated.keypoints, every.keypoints)
    assert len(runs) < 0.5 * n_every, (len(runs), n_every)


def test_a_tile_counts_as_changed_once_someone_steps_in(newcomer):
    """The tile signatures: a still tile stays unchanged however often it is compared (the
    signature is kept from the last run), the tile the person steps into changes, a tile away
    from them does not; a tile in which a tracked person was lost counts as changed."""
    from anthrotap.mesh.detect import _UnchangedTiles

    here, away = (0, 0, 180), (460, 180, 180)  # the person stands at x 60-116, y 40-121
    tiles = _UnchangedTiles(16, 1.0, [here, away])
    assert tiles.needs_search(0, newcomer[0]) and tiles.needs_search(1, newcomer[0])  # never run: searched
    for t in (1, 16):
        assert not tiles.needs_search(0, newcomer[t]) and not tiles.needs_search(1, newcomer[t])
    assert tiles.needs_search(0, newcomer[17]) and not tiles.needs_search(1, newcomer[17])
    assert not tiles.needs_search(0, newcomer[18])  # searched at 17: as at that run
    tiles.forget(88.0, 80.0)  # someone tracked there was lost: their tile is searched again
    assert tiles.needs_search(0, newcomer[18]) and not tiles.needs_search(1, newcomer[18])


@pytest.fixture(scope="module")
def walker_and_newcomer(sample_video):
    """The newcomer clip's background and newcomer (from frame 17 on, 81 px tall, top left), plus
    a real person 162 px tall (cut from Sports2D frame 60) who walks 3 px a frame across the
    middle of the frame from the start, so the tiles they cross change every frame."""
    import cv2

    frames, _ = read_frames(sample_video, DecodeConfig(max_side=640, max_frames=61))
    frame = frames[60]
    walker = frame[190:352, 445:556]
    small = cv2.resize(walker, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    clip = np.repeat(cv2.GaussianBlur(frame, (0, 0), 40)[None], 32, 0)
    for t in range(32):
        x = 200 + 3 * t
        clip[t, 150:150 + walker.shape[0], x:x + walker.shape[1]] = walker
    clip[17:, 40:40 + small.shape[0], 60:60 + small.shape[1]] = small
    return clip


def test_a_tracked_walker_does_not_make_their_tiles_changed(walker_and_newcomer, monkeypatch):
    """``unchanged_besides_people``: the cells a tracked person covers (and those they walked off
    that show the background a run saw before) are left out of a tile's change, so the tiles a walker crosses are not searched again for
    their motion alone; the newcomer in another part of the frame is still found in the same
    frame, with the same landmarks, as with every tile searched."""
    from anthrotap.mesh import blazepose

    clip = walker_and_newcomer
    runs = []
    detect = blazepose.BlazePose.detect
    monkeypatch.setattr(blazepose.BlazePose, "detect", lambda self, image: runs.append(1) or detect(self, image))
    every = detect_people(clip, 30.0, DetectionConfig(unchanged_below=0))
    runs.clear()
    gated = detect_people(clip, 30.0, DetectionConfig(unchanged_besides_people=False))
    n_gated = len(runs)
    runs.clear()
    besides = detect_people(clip, 30.0, DetectionConfig(unchanged_besides_people=True))
    assert (every.count[:17] == 1).all() and (every.count[24:] == 2).all()  # the walker, then the newcomer too
    np.testing.assert_array_equal(besides.count, every.count)
    np.testing.assert_array_equal(besides.keypoints, every.keypoints)
    assert len(runs) < n_gated, (len(runs), n_gated)  # the walker's tiles are searched less


def test_cells_a_tracked_person_covers_are_left_out_of_the_change(walker_and_newcomer):
    """The tile signatures with ``besides_people``: the walker's own motion leaves their tile
    unchanged when their boxes are given (and changed when not, or without the option) until
    they walk off cells that no run saw uncovered; the newcomer stepping into the tile outside
    the walker's boxes changes it."""
    from anthrotap.mesh.detect import _UnchangedTiles

    clip = walker_and_newcomer
    tile = (0, 0, 360)  # holds the newcomer (x 60-116, y 40-121) and the walker's start (x 200-311, y 150-312)
    box = lambda t: np.array([200 + 3 * t, 150, 311 + 3 * t, 312], np.float32)
    plain = _UnchangedTiles(16, 1.0, [tile])
    tiles = _UnchangedTiles(16, 1.0, [tile], besides_people=True)
    assert plain.needs_search(0, clip[0]) and tiles.needs_search(0, clip[0], [box(0)])
    assert plain.needs_search(0, clip[4])  # the walker moved: changed
    assert not tiles.needs_search(0, clip[4], [box(4)])  # boxes now and at the last run (0) cover the motion
    # by 12 it walked off cells of its start that no run saw uncovered (the walker's pixels at 0):
    # they count (someone could have stood behind it); from that run on they are background seen
    assert tiles.needs_search(0, clip[12], [box(12)])
    assert not tiles.needs_search(0, clip[16], [box(16)])
    assert tiles.needs_search(0, clip[20], [box(20)])  # the newcomer stepped in, outside the boxes
    untold = _UnchangedTiles(16, 1.0, [tile], besides_people=True)
    assert untold.needs_search(0, clip[0], [box(0)])
    assert untold.needs_search(0, clip[12])  # no boxes now: the walker's cells beyond their last boxes count


@pytest.fixture(scope="module")
def walker_and_hidden(sample_video):
    """The walker clip's background and walker (162 px tall, 3 px a frame to the right from x 200),
    and a still person 81 px tall (the newcomer, cut from the same real frame) standing behind the
    walker's start (x 215-270, y 200-281): hidden at first, uncovered as the walker walks off
    (fully by frame 24)."""
    import cv2

    frames, _ = read_frames(sample_video, DecodeConfig(max_side=640, max_frames=61))
    frame = frames[60]
    walker = frame[190:352, 445:556]
    small = cv2.resize(walker, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    clip = np.repeat(cv2.GaussianBlur(frame, (0, 0), 40)[None], 40, 0)
    clip[:, 200:200 + small.shape[0], 215:215 + small.shape[1]] = small
    for t in range(40):
        x = 200 + 3 * t
        clip[t, 150:150 + walker.shape[0], x:x + walker.shape[1]] = walker
    return clip


def test_someone_a_tracked_walker_uncovers_is_found(walker_and_hidden):
    """``unchanged_besides_people`` leaves a tracked person's cells out of a tile's change, but not
    the cells they walk off where something else than the background seen before shows: the
    person who stood behind them is found in the same frame, with the same landmarks, as with
    every tile searched."""
    clip = walker_and_hidden
    every = detect_people(clip, 30.0, DetectionConfig(unchanged_below=0))
    besides = detect_people(clip, 30.0, DetectionConfig(unchanged_besides_people=True))
    assert every.count[0] == 1 and (every.count[-8:] == 2).all(), every.count  # the walker; then both
    np.testing.assert_array_equal(besides.count, every.count)
    np.testing.assert_array_equal(besides.keypoints, every.keypoints)


def test_cells_a_person_walks_off_count_unless_the_old_background_is_back():
    """The tile signatures with ``besides_people``: where a tracked person (value 200 on a flat 100
    background) walks off cells the detector saw as background at an earlier run, the tile is
    unchanged; where the cells they walk off show something else (someone who stood behind them,
    value 50), it is changed."""
    from anthrotap.mesh.detect import _UnchangedTiles

    def frame(x, behind=False):
        f = np.full((360, 360, 3), 100, np.uint8)
        if behind:
            f[100:260, 110:150] = 50
        f[100:260, x:x + 60] = 200
        return f

    box = lambda x: np.array([x, 100, x + 60, 260], np.float32)
    tiles = _UnchangedTiles(16, 1.0, [(0, 0, 360)], besides_people=True)
    replay = _UnchangedTiles(16, 1.0, [(0, 0, 360)], besides_people=True)
    for t in (tiles, replay):
        assert t.needs_search(0, frame(250), [box(250)])  # first look: the background at x 76-184 seen
        assert t.needs_search(0, frame(100), [box(100)])  # it walked off cells not seen uncovered before
    assert not tiles.needs_search(0, frame(200), [box(200)])  # off x 100-160: the background seen at 250 is back
    assert replay.needs_search(0, frame(200, behind=True), [box(200)])  # off x 100-160: someone else is there


def test_only_people_standing_apart_have_their_cells_left_out():
    """Where tracked people bunch (their boxes, grown by 15%, touch), someone may step out from
    behind one of them, so ``unchanged_besides_people`` leaves out only the cells of people who
    stand apart from everyone else."""
    from anthrotap.mesh.detect import _apart

    alone = np.array([400, 100, 440, 220], np.float32)
    pair = [np.array([100, 100, 140, 220], np.float32), np.array([160, 100, 200, 220], np.float32)]  # 20 px gap
    kept = _apart(pair + [alone])
    assert len(kept) == 1 and np.array_equal(kept[0], alone)
    assert len(_apart([pair[0], np.array([300, 100, 340, 220], np.float32)])) == 2  # 160 px apart


def test_the_litert_runtime_does_not_import_mediapipe(sample_video):
    """The default runtime reads the two tflite files from the mediapipe wheel without importing
    mediapipe (its import costs ~0.5 s of every cold start, matplotlib included): a fresh process
    detects the person and has neither module loaded."""
    import subprocess
    import sys

    code = ("import sys; from anthrotap.video import DecodeConfig, read_frames; "
            "from anthrotap.mesh.detect import detect_people; "
            f"frames, fps = read_frames({str(sample_video)!r}, DecodeConfig(max_side=640, max_frames=61)); "
            "d = detect_people(frames[58:61], fps); "
            "print(int(d.count.max()), 'mediapipe' in sys.modules, 'matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    found, mediapipe, matplotlib = out.stdout.split()[-3:]
    assert int(found) >= 1 and (mediapipe, matplotlib) == ("False", "False"), out.stdout + out.stderr


def test_a_person_in_a_flip_is_followed_to_where_they_land(sample_video):
    """Frames 155-199 of the real clip: the man on the box does a flip off it (upside down in
    frames ~172-182) and lands. The person detector loses him in the air and finds him again on
    landing, a new track. Following the track's end with the landmark model alone (turned ROIs,
    then its own next-frame ROI) finds him in the air and joins the two tracks; without it
    (follow_turns=0) he stays two tracks. The frames found in the air lie on his path: between
    where he was last seen on the box and where he lands."""
    from anthrotap.mesh.recall import RecallConfig, recover_missed
    from anthrotap.mesh.track import track_people

    frames, fps = read_frames(sample_video, DecodeConfig(max_side=640, max_frames=200))
    frames = frames[155:200]
    config = DetectionConfig()
    tracks = track_people(detect_people(frames, fps, config))
    boxes = keypoint_boxes(tracks.keypoints, tracks.confidence)
    centre_x = np.nanmedian((boxes[..., 0] + boxes[..., 2]) / 2, axis=1)
    his = [p for p in range(tracks.n_people) if 250 < centre_x[p] < 450]  # the woman walks at x < 160
    assert len(his) == 2, "the detector alone splits him (the reason for following)"
    before, after = sorted(his, key=lambda p: np.flatnonzero(tracks.observed[p])[0])
    last, first = np.flatnonzero(tracks.observed[before])[-1], np.flatnonzero(tracks.observed[after])[0]
    assert first - last > 3

    split, split_stats = recover_missed(frames, tracks, config, RecallConfig(follow_turns=0))
    joined, stats = recover_missed(frames, tracks, config)
    assert split_stats["merged"] == 0 and split.n_people == tracks.n_people
    assert stats["merged"] == 1 and stats["followed"] >= 3 and joined.n_people == tracks.n_people - 1
    on_him = lambda p, t, q: box_iou(keypoint_boxes(joined.keypoints[p, t], joined.confidence[p, t]), boxes[q, t]) > 0.5
    man = [p for p in range(joined.n_people) if joined.observed[p, last] and joined.observed[p, first]
           and on_him(p, last, before) and on_him(p, first, after)]
    assert len(man) == 1
    air = np.arange(last + 1, first)
    assert joined.observed[man[0], air].all()
    path = np.array([min(boxes[before, last, 0], boxes[after, first, 0]) - 30, min(boxes[before, last, 1], boxes[after, first, 1]) - 30,
                     max(boxes[before, last, 2], boxes[after, first, 2]) + 30, max(boxes[before, last, 3], boxes[after, first, 3]) + 30])
    found = keypoint_boxes(joined.keypoints[man[0], air], joined.confidence[man[0], air])
    mid = (found[:, :2] + found[:, 2:]) / 2
    assert ((mid >= path[:2]) & (mid <= path[2:])).all()


def test_the_bundled_samples_second_clip_has_one_track_per_person(sample_video):
    """The second clip of the bundled sample (frames 115-229 of the real clip as the JPEGs
    ``anthrotap make-sample`` writes) holds the woman and the man who flips off the box. Through
    the stage's steps (detection, tracking, recall, re-link, short tracks dropped) it ends with
    2 tracks, at 30 fps (as the deployment reads it) and at 10 fps (the CLI's default rate for
    Let's Dance frames). At 30 fps the landing track began with a stray box, the man's strewn
    landmarks mid-flip, which kept recall from following him into it (``stray_growth=None``: 3
    tracks). At 10 fps the backlit man's look changes on the box a little closer to the woman's
    (seen across the frame) than to his own before, which the old slide rule
    (``slide_margin=0``) cut into a third track."""
    import cv2

    from anthrotap.mesh.recall import RecallConfig, recover_missed
    from anthrotap.mesh.reid import ReidConfig, relink_tracks
    from anthrotap.mesh.track import TrackingConfig, drop_short_tracks, drop_stray_ends, track_people
    from anthrotap.sample import SAMPLE_CLIPS

    _, start, end = SAMPLE_CLIPS[1]
    frames, _ = read_frames(sample_video, DecodeConfig(max_side=640))

    def jpeg(f):  # as make-sample writes it and the decode stage reads it back
        data = cv2.imencode(".jpg", cv2.cvtColor(f, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])[1]
        return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    frames = np.stack([jpeg(f) for f in frames[start:end]])
    config, recall = DetectionConfig(), RecallConfig()

    found = {fps: detect_people(frames, fps, config) for fps in (30.0, 10.0)}  # the settings below come after

    def people(fps, tracking=TrackingConfig(), reid=ReidConfig()):
        tracks = track_people(found[fps], tracking.model_copy(update={"min_track_frames": 2}))
        tracks, _ = drop_stray_ends(tracks, tracking.stray_growth, max_gap=tracking.max_gap)
        tracks, _ = recover_missed(frames, tracks, config, recall)
        tracks, _ = relink_tracks(frames, tracks, reid, recall.max_gap)
        return drop_short_tracks(tracks, tracking.min_track_frames, tracking.min_height_px).n_people

    assert people(30.0) == 2
    assert people(30.0, tracking=TrackingConfig(stray_growth=None)) == 3
    assert people(10.0) == 2
    assert people(10.0, reid=ReidConfig(slide_margin=0.0)) == 3
