"""Identity tracking on hand-made detections: crossing people, gaps, short tracks, duplicates."""

import numpy as np
import pytest

from anthrotap.mesh.boxes import box_iou, keypoint_boxes
from anthrotap.mesh.detect import Detections
from anthrotap.mesh.track import TrackingConfig, bridged_frames, track_people


def _person(centre, height=100.0, n=33, seed=0):
    """33 keypoints spread over a box of the given height around ``centre``."""
    rng = np.random.default_rng(seed)
    offsets = rng.uniform(-0.5, 0.5, (n, 2)) * np.array([0.4 * height, height])
    return (np.asarray(centre) + offsets).astype(np.float32)


def _detections(frames):
    """frames: list of lists of (xy (33,2)) -> Detections with confidence 1."""
    return Detections.from_lists([[(xy, np.ones(33, np.float32), np.zeros((33, 3), np.float32)) for xy in f]
                                  for f in frames])


def test_two_people_walking_past_each_other_keep_identities():
    frames = []
    for t in range(40):
        a = _person((100 + 5 * t, 200), seed=1)
        b = _person((400 - 5 * t, 220), seed=2)
        frames.append([b, a] if t % 2 else [a, b])  # detector order changes every frame
    tracks = track_people(_detections(frames))
    assert tracks.n_people == 2
    assert tracks.observed.all()
    # identity 0 starts on the left and keeps moving right
    x = np.nanmean(tracks.keypoints[..., 0], axis=-1)
    assert (np.diff(x[np.argmin(x[:, 0])]) > 0).all()
    assert (np.diff(x[np.argmax(x[:, 0])]) < 0).all()


def test_short_gap_is_bridged_and_long_gap_splits():
    short = [[_person((100 + 3 * t, 200))] if not 10 <= t < 15 else [] for t in range(40)]
    tracks = track_people(_detections(short), TrackingConfig(max_gap=6))
    assert tracks.n_people == 1
    assert tracks.bridged[0, 10:15].all() and tracks.bridged.sum() == 5
    long_gap = [[_person((100 + 3 * t, 200))] if not 10 <= t < 30 else [] for t in range(45)]
    tracks = track_people(_detections(long_gap), TrackingConfig(max_gap=6))
    assert tracks.n_people == 2
    assert not tracks.bridged.any()


def test_short_tracks_are_dropped_and_duplicates_merged():
    frames = [[_person((100, 200)), _person((101, 201))] + ([_person((500, 200), seed=3)] if t < 4 else [])
              for t in range(30)]
    tracks = track_people(_detections(frames), TrackingConfig(min_track_frames=10))
    assert tracks.n_people == 1  # the duplicate is merged, the 4-frame person dropped
    assert tracks.observed.sum() == 30


def test_box_iou_and_bridged_frames():
    assert box_iou([0, 0, 10, 10], [0, 0, 10, 10]) == 1.0
    assert box_iou([0, 0, 10, 10], [5, 0, 15, 10]) == 50 / 150
    assert box_iou([0, 0, 1, 1], [np.nan] * 4) == 0.0
    obs = np.array([[1, 0, 0, 1, 0, 0, 0, 0, 1]], bool)
    np.testing.assert_array_equal(bridged_frames(obs, 2)[0], [0, 1, 1, 0, 0, 0, 0, 0, 0])
    kp = np.array([[[0, 0], [10, 20], [5, 5]]], np.float32)
    np.testing.assert_allclose(keypoint_boxes(kp, np.array([[1, 1, 0.1]]))[0], [0, 0, 10, 20])


def _mirrored(xy):
    from anthrotap.mesh.landmarks import BLAZEPOSE_FLIP

    return xy[BLAZEPOSE_FLIP]


def test_a_left_right_swap_of_the_detector_does_not_end_the_track():
    """BlazePose relabels left/right for runs of frames; the person is the same (one track)."""
    frames = []
    for t in range(40):
        xy = _person((100 + 4 * t, 200), height=160, seed=5)
        frames.append([_mirrored(xy) if 12 <= t < 20 else xy])
    tracks = track_people(_detections(frames), TrackingConfig(max_cost=0.5))
    assert tracks.n_people == 1 and tracks.observed.all()
    # the detections are stored as detected (the orientation step repairs the labels)
    np.testing.assert_array_equal(tracks.keypoints[0, 15], frames[15][0])


def test_box_overlap_is_intersection_over_the_smaller_box():
    from anthrotap.mesh.boxes import box_overlap

    assert box_overlap([0, 0, 10, 10], [2, 2, 6, 6]) == 1.0  # inside: a partial duplicate
    assert box_overlap([0, 0, 10, 10], [5, 0, 15, 10]) == 0.5
    assert box_overlap([0, 0, 1, 1], [np.nan] * 4) == 0.0


def test_partial_tile_detection_of_a_found_person_is_a_duplicate():
    """A person cut by a tile edge gives a smaller box inside the whole one (IoU small, but a
    duplicate); a person elsewhere is new."""
    from anthrotap.mesh.detect import _new_people

    whole = _person((200, 200), height=200, seed=1)
    part = whole.copy()
    part[:, 1] = np.clip(part[:, 1], 100, 160)  # the top third only
    other = _person((500, 200), height=200, seed=2)
    c = np.ones(33, np.float32)
    w = np.zeros((33, 3), np.float32)
    found = _new_people([(whole, c, w)], [(part, c, w), (other, c, w)])
    assert found == [1]  # the index of `other`


def test_tile_levels_cover_the_frame_with_smaller_windows():
    from anthrotap.mesh.detect import _tile_windows

    level1 = _tile_windows(360, 640, 1)
    assert [side for *_, side in level1] == [360] * 3
    both = _tile_windows(360, 640, 2)
    small = [w for w in both if w[2] == 180]
    assert len(both) == len(level1) + len(small) and len(small) >= 8
    covered = np.zeros((360, 640), bool)
    for left, top, side in small:
        assert 0 <= left and left + side <= 640 and 0 <= top and top + side <= 360
        covered[top:top + side, left:left + side] = True
    assert covered.all()
    assert _tile_windows(400, 400, 1) == []  # a square frame: the full-frame pass covers it


def test_gap_walk_stops_where_the_person_is_hidden():
    """Crops walk into a gap from both ends and give up on a side after ``misses`` crops in a
    row found nobody: a person hidden in the middle of the gap costs 2 x misses crops there,
    the frames near both ends are still recovered, and misses=0 tries every frame."""
    from anthrotap.mesh.recall import _walk_gap

    box = np.array([100, 100, 150, 250], np.float32)
    xy = np.stack(np.meshgrid(np.linspace(100, 150, 11), np.linspace(100, 250, 3)), -1).reshape(-1, 2)[:33]
    person = (xy.astype(np.float32), np.ones(33, np.float32), np.zeros((33, 3), np.float32))
    visible = {10, 11, 12, 18, 19}  # hidden in frames 13-17

    class Crops:  # what _walk_gap needs of a CropDetector: detect(t, box) -> person or None
        def __init__(self):
            self.asked = []

        def detect(self, t, _box):
            self.asked.append(t)
            return person if t in visible else None

    frames_in_gap = np.arange(10, 20)
    boxes = np.tile(box, (30, 1))
    for misses, crops_expected in ((2, 9), (0, 10)):
        crops = Crops()
        found = _walk_gap(crops, frames_in_gap, boxes, 0.3, misses)
        assert sorted(found) == sorted(visible)
        assert len(crops.asked) == crops_expected and len(set(crops.asked)) == len(crops.asked)
    visible = set()
    crops = Crops()
    assert _walk_gap(crops, frames_in_gap, boxes, 0.3, 2) == {} and len(crops.asked) == 4


def test_tracks_too_small_to_be_people_are_dropped():
    """A track whose keypoint box is a few pixels tall (a pose-like speck in foliage, as the
    tile search finds on the real clip) is dropped with min_height_px; a person-sized one stays,
    and so does the speck without the threshold."""
    from anthrotap.mesh.track import PersonTracks, drop_short_tracks

    T = 12
    person = np.stack([_person((200, 200), height=150, seed=1)] * T)
    speck = np.stack([_person((400, 100), height=6, seed=2)] * T)
    kp = np.stack([person, speck]).astype(np.float32)
    conf = np.ones(kp.shape[:3], np.float32)
    world = np.zeros(kp.shape[:3] + (3,), np.float32)
    observed = np.ones((2, T), bool)
    tracks = PersonTracks(kp, conf, world, observed, np.zeros_like(observed))
    kept = drop_short_tracks(tracks, 10, min_height_px=16)
    assert kept.n_people == 1 and np.array_equal(kept.keypoints[0], person)
    assert drop_short_tracks(tracks, 10).n_people == 2


def test_the_body_roi_turns_with_the_body():
    """The ROI a track end is followed from points the hips-to-shoulders direction up (mediapipe's
    rotation: 0 upright, pi upside down, pi/2 lying head to the left ... as Roi.from_points), is
    centred on the hips and grows with the farthest sure landmark; unsure hips give none."""
    from anthrotap.mesh.recall import _body_roi

    xy = np.full((33, 2), 200.0, np.float32)
    xy[[23, 24]] = [[190, 200], [210, 200]]  # hips
    xy[[11, 12]] = [[185, 150], [215, 150]]  # shoulders 50 px above
    xy[0] = [200, 130]  # nose, 70 px above the hips: the farthest
    conf = np.ones(33, np.float32)
    upright = _body_roi(xy, conf)
    assert (upright.cx, upright.cy) == (200.0, 200.0)
    assert abs(upright.rotation) < 1e-9 and upright.size == pytest.approx(2 * 70 * 1.25)
    flipped = _body_roi(2 * np.array([200.0, 200.0]) - xy, conf)  # the same body turned half a turn
    assert abs(abs(flipped.rotation) - np.pi) < 1e-9 and flipped.size == pytest.approx(upright.size)
    conf[23] = 0.1
    assert _body_roi(xy, conf) is None


def test_a_followed_end_joins_the_track_that_begins_where_it_leads():
    """_met finds the one track that begins (or, backwards, ends) in a frame over a box (or
    since the frame the end was followed from), and _merge moves its observations into the
    followed track, keeping the followed pose where both have one; a track already observed
    before is someone else."""
    from anthrotap.mesh.recall import _merge, _met
    from anthrotap.mesh.track import PersonTracks

    T = 12
    kp = np.full((3, T, 33, 2), np.nan, np.float32)
    conf = np.zeros((3, T, 33), np.float32)
    observed = np.zeros((3, T), bool)
    for p, frames, centre in ((0, range(0, 5), (100, 100)), (1, range(6, 12), (140, 100)), (2, range(0, 12), (400, 100))):
        for t in frames:
            kp[p, t], conf[p, t], observed[p, t] = _person(centre, seed=t), 1.0, True
    tracks = PersonTracks(kp, conf, np.zeros((3, T, 33, 3), np.float32), observed, np.zeros_like(observed))
    followed_box = keypoint_boxes(_person((140, 100), seed=6), np.ones(33))
    assert _met(tracks, 0, 6, 1, followed_box, 0.3) == 1
    assert _met(tracks, 0, 7, 1, followed_box, 0.3) is None  # track 1 began before frame 7 ...
    assert _met(tracks, 0, 7, 1, followed_box, 0.3, since=6) == 1  # ... but not before track 0 was followed
    assert _met(tracks, 1, 6, -1, followed_box, 0.3) is None  # track 1 itself is the only one there
    assert _met(tracks, 0, 6, 1, keypoint_boxes(_person((400, 100), seed=6), np.ones(33)), 0.3) is None  # track 2: seen before
    followed = _person((141, 101), seed=99)  # track 0 followed into frame 6, where track 1 also has a stray find
    tracks.keypoints[0, 6], tracks.confidence[0, 6], tracks.observed[0, 6] = followed, 1.0, True
    _merge(tracks, 0, 1)
    assert tracks.observed[0].tolist() == [True] * 5 + [False] + [True] * 6 and not tracks.observed[1].any()
    np.testing.assert_array_equal(tracks.keypoints[0, 8], _person((140, 100), seed=8))
    np.testing.assert_array_equal(tracks.keypoints[0, 6], followed)  # the followed pose is kept


def test_an_end_beside_someone_is_not_followed():
    """_near_someone: another track's box touching the end's box in that frame or the next (or
    the one before) keeps the end from being followed; one observed further away does not."""
    from anthrotap.mesh.recall import _near_someone
    from anthrotap.mesh.track import PersonTracks

    T = 6
    kp = np.full((2, T, 33, 2), np.nan, np.float32)
    conf = np.zeros((2, T, 33), np.float32)
    observed = np.zeros((2, T), bool)
    for t in range(T):
        kp[0, t], conf[0, t], observed[0, t] = _person((100, 100), seed=t), 1.0, True
    kp[1, 4], conf[1, 4], observed[1, 4] = _person((130, 100), seed=9), 1.0, True  # beside track 0, frame 4 only
    tracks = PersonTracks(kp, conf, np.zeros((2, T, 33, 3), np.float32), observed, np.zeros_like(observed))
    box = keypoint_boxes(kp[0, 3], conf[0, 3])
    assert _near_someone(tracks, 0, 3, box) and _near_someone(tracks, 0, 5, box)
    assert not _near_someone(tracks, 0, 1, box)
    kp[1, 4] = _person((400, 100), seed=9)  # far away
    assert not _near_someone(tracks, 0, 3, box)


def test_a_stray_big_box_at_a_track_end_is_dropped():
    """A track that begins with a box twice the size of its next boxes, barely overlapping them
    (landmarks strewn round a person mid-flip, which the tracker matched because the person was
    inside it), loses that first frame; so does a track that ends with one. A person who comes
    nearer (boxes growing frame by frame) and a person whose first box overlaps the next keep
    every frame."""
    from anthrotap.mesh.track import PersonTracks, drop_stray_ends

    T = 12
    landing = np.stack([_person((300, 250), height=100, seed=1)] * T)
    landing[0] = _person((200, 150), height=260, seed=3)  # big, up and to the left
    leaving = np.stack([_person((500, 250), height=100, seed=2)] * T)
    leaving[-1] = _person((600, 150), height=260, seed=4)
    nearer = np.stack([_person((100, 250), height=h, seed=5) for h in np.geomspace(60, 240, T)])
    crouched = np.stack([_person((400, 250), height=100, seed=6)] * T)
    crouched[0] = _person((400, 250), height=160, seed=7)  # bigger, but over the same place
    kp = np.stack([landing, leaving, nearer, crouched]).astype(np.float32)
    conf = np.ones(kp.shape[:3], np.float32)
    observed = np.ones((4, T), bool)
    tracks = PersonTracks(kp, conf, np.zeros(kp.shape[:3] + (3,), np.float32), observed, np.zeros_like(observed))
    out, dropped = drop_stray_ends(tracks, 1.5)
    assert dropped == 2
    assert not out.observed[0, 0] and out.observed[0, 1:].all() and np.isnan(out.keypoints[0, 0]).all()
    assert not out.observed[1, -1] and out.observed[1, :-1].all()
    assert out.observed[2:].all() and np.array_equal(out.keypoints[2:], kp[2:])
    assert tracks.observed.all(), "the input is left alone"
    assert drop_stray_ends(tracks, 3.0)[1] == 0
