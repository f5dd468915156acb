"""Crop re-runs with the people in front painted out (mesh.recall, mesh.detect.paint_out, MaskPool.cover)."""

import numpy as np
import pytest

from anthrotap.mesh.boxes import keypoint_boxes
from anthrotap.mesh.detect import DetectionConfig, MaskPool, detect_people, paint_out
from anthrotap.mesh.recall import RecallConfig, recover_missed
from anthrotap.mesh.silhouette import mask_pool
from anthrotap.mesh.track import TrackingConfig, drop_stray_ends, track_people
from anthrotap.synth import SceneConfig, generate_scene, render_scene
from anthrotap.synth.evaluate import named_people
from anthrotap.synth.referee import pinhole


def test_paint_out_fills_the_hole_from_round_it_and_leaves_the_rest():
    """A red figure on a grey wall, painted out: its pixels take the wall's grey, every other
    pixel keeps its value, the input is left alone, and a hole outside the crop's square is not
    touched."""
    frame = np.full((120, 160, 3), 120, np.uint8)
    frame[:, :20] = (30, 60, 90)  # a far wall of another colour, outside the square
    frame[40:80, 70:90] = (200, 20, 20)
    hole = np.zeros((120, 160), bool)
    hole[38:82, 68:92] = True
    hole[50:60, 2:12] = True  # outside the square round the box
    before = frame.copy()
    out = paint_out(frame, hole, np.array([70, 40, 90, 80], np.float32), scale=1.4)
    assert np.array_equal(frame, before)
    assert np.abs(out[40:80, 70:90].astype(int) - 120).max() <= 6  # the figure was 80-100 off
    assert np.array_equal(out[~hole], frame[~hole])
    assert np.array_equal(out[50:60, 2:12], frame[50:60, 2:12])


def test_mask_pool_cover_marks_the_pixels_of_the_masks():
    """A mask kept for a person (a rectangle over the model's input) covers the same rectangle of
    frame pixels; a box the pool holds no mask for gives None."""
    pool = MaskPool(side=64, scale=1.3)
    xy = np.array([[100.0, 50.0], [140.0, 150.0]] * 17, np.float32)[:33]  # the landmarks' box: 100-140 x 50-150
    person = (xy, np.ones(33, np.float32), np.zeros((33, 3), np.float32))
    mask = np.zeros((200, 200), np.float32)  # the model's input: frame pixels 1:1 from (0, 0)
    mask[60:140, 105:135] = 1.0  # rows y 60-139, columns x 105-134
    pool.add(0, person, mask, (1.0, 0.0, 0.0))
    cover = pool.cover(0, keypoint_boxes(xy, person[1])[None], (200, 240), grow=0)
    truth = np.zeros((200, 240), bool)
    truth[60:140, 105:135] = True
    iou = (cover & truth).sum() / (cover | truth).sum()
    assert iou > 0.9
    assert pool.cover(0, np.array([[10, 10, 30, 40]], np.float32), (200, 240)) is None
    assert pool.cover(1, keypoint_boxes(xy, person[1])[None], (200, 240)) is None


@pytest.fixture(scope="module")
def crossing(body):
    """Two people crossing (the benchmark's "2p crossing" scene, 30 fps, 60 frames): the one
    behind is lost while the other passes in front."""
    scene = generate_scene(SceneConfig(n_people=2, n_frames=60, fps=30, seed=7, depth_range_m=(4.0, 6.0)), body)
    video = render_scene(scene, body.rest_vertices, style="person")
    masks = mask_pool()
    tracks = track_people(detect_people(video, 30.0, DetectionConfig(), masks), TrackingConfig(min_track_frames=2))
    tracks, _ = drop_stray_ends(tracks)
    K = scene.intrinsics
    truth = pinhole(scene.vertices.astype(np.float64), K.fx, K.fy, K.cx, K.cy)  # (P, T, V, 2)
    return video, tracks, masks, truth


def _on_whom(tracks, truth):
    """(P_tracks, T) index of the scene person whose projected box centre lies within a third
    of their height of the track's keypoint box centre, -1 where none or not observed."""
    box = np.concatenate([truth.min(2), truth.max(2)], -1)  # (S, T, 4)
    centre, height = (box[..., :2] + box[..., 2:]) / 2, box[..., 3] - box[..., 1]
    out = np.full(tracks.observed.shape, -1)
    for p, t in zip(*np.nonzero(tracks.observed)):
        b = keypoint_boxes(tracks.keypoints[p, t], tracks.confidence[p, t])
        d = np.linalg.norm(centre[:, t] - (b[:2] + b[2:]) / 2, axis=-1) / height[:, t]
        out[p, t] = int(np.argmin(d)) if d.min() < 1 / 3 else -1
    return out


def test_the_person_behind_is_found_once_the_one_in_front_is_painted_out(crossing):
    """Where a track ends because the person went behind someone, the crop there (found only the
    one in front, whose track has it) is run again with the one in front painted out: the person
    behind is found for frames in which no track had them, and every such frame lies on the
    person the track was following."""
    video, tracks, masks, truth = crossing
    S, T = truth.shape[:2]
    off, off_stats = recover_missed(video, tracks, DetectionConfig(), RecallConfig(paint_others=False), masks)
    on, stats = recover_missed(video, tracks, DetectionConfig(), RecallConfig(), masks)
    assert off_stats["painted"] == 0 and stats["painted"] >= 8

    seen_off, seen_on = _on_whom(off, truth), _on_whom(on, truth)
    had = lambda seen, s: np.array([(seen[:, t] == s).any() for t in range(T)])
    gained = sum(int((had(seen_on, s) & ~had(seen_off, s)).sum()) for s in range(S))
    assert gained >= 8
    added = on.observed & ~off.observed  # the painted crops' frames, and plain crops' that walk on from them
    assert added.sum() >= stats["painted"]
    for p, t in zip(*np.nonzero(added)):
        own = seen_on[p][off.observed[p]]  # whom the track was on before
        person = np.bincount(own[own >= 0]).argmax()
        assert seen_on[p, t] == person, (p, t)


@pytest.fixture(scope="module")
def leave_and_return(body):
    """The benchmark's "2p leave+return" scene (30 fps, 60 frames): two people who cross, one
    leaving the frame and coming back; tracked as the stage does before the crop re-runs, and
    each scene person's projected regressor keypoints (FIT_NAMES order), (S, T, K, 2)."""
    from anthrotap.mesh.keypoints import KeypointModel

    scene = generate_scene(SceneConfig(n_people=2, n_frames=60, fps=30, seed=9, leave_and_return=True,
                                       depth_range_m=(4.0, 6.0)), body)
    video = render_scene(scene, body.rest_vertices, style="person")
    masks = mask_pool()
    tracks = track_people(detect_people(video, 30.0, DetectionConfig(), masks), TrackingConfig(min_track_frames=2))
    tracks, _ = drop_stray_ends(tracks)
    K = scene.intrinsics
    km = KeypointModel(body)
    truth = np.stack([pinhole(km.from_vertices(scene.vertices[:, t]).astype(np.float64), K.fx, K.fy, K.cx, K.cy)
                      for t in range(scene.vertices.shape[1])], 1)
    return video, tracks, masks, truth


def test_a_crop_does_not_take_someone_another_track_holds_in_that_frame(leave_and_return):
    """Where two people cross, a gap's interpolated box (or the box past a track end) overlaps the
    other person, and the crop there finds that person again, who already has a track in the frame:
    the track then holds both people by turns. Such finds are refused; the crops still fill frames."""
    video, tracks, masks, truth = leave_and_return

    def taken_twice(out):
        named = named_people(out.keypoints, out.confidence, out.observed, truth)
        added = out.observed & ~tracks.observed
        return sum(int(((named[:, t] == named[p, t]) & out.observed[:, t]).sum() > 1)
                   for p, t in zip(*np.nonzero(added)) if named[p, t] >= 0), int(added.sum())

    before, stats_before = recover_missed(video, tracks, DetectionConfig(), RecallConfig(duplicate_distance=None),
                                          masks)
    after, stats = recover_missed(video, tracks, DetectionConfig(), RecallConfig(), masks)
    twice_before, added_before = taken_twice(before)
    twice_after, added_after = taken_twice(after)
    assert twice_before >= 3  # the rule before: the other person found again
    assert twice_after == 0
    assert added_after >= added_before - twice_before - 2
    assert stats_before["held_by_others"] == 0 and stats["held_by_others"] >= twice_before
