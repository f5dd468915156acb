"""Cut-and-relink of person tracks by appearance, on drawn frames with known identities."""

import cv2
import numpy as np

from anthrotap.mesh.landmarks import BLAZEPOSE_NAMES
from anthrotap.mesh.reid import ReidConfig, appearance_descriptors, relink_tracks
from anthrotap.mesh.track import PersonTracks, bridged_frames

I = BLAZEPOSE_NAMES.index
H, W, T = 240, 480, 40
COLOURS = {"red": ((200, 40, 40), (40, 40, 120)), "green": ((40, 180, 60), (150, 120, 40))}


def _skeleton(cx, cy=120.0, h=120.0):
    """33 landmarks of an upright person centred at (cx, cy), height h."""
    kp = np.tile(np.float32([cx, cy - 0.45 * h]), (33, 1))  # face points at the head
    for side, dx in (("left", 0.12), ("right", -0.12)):
        kp[I(f"{side}_shoulder")] = (cx + dx * h, cy - 0.3 * h)
        kp[I(f"{side}_elbow")] = (cx + 1.5 * dx * h, cy - 0.1 * h)
        kp[I(f"{side}_wrist")] = (cx + 1.6 * dx * h, cy + 0.05 * h)
        kp[I(f"{side}_hip")] = (cx + 0.7 * dx * h, cy + 0.05 * h)
        kp[I(f"{side}_knee")] = (cx + 0.7 * dx * h, cy + 0.28 * h)
        for part in ("ankle", "heel", "foot_index"):
            kp[I(f"{side}_{part}")] = (cx + 0.7 * dx * h, cy + 0.5 * h)
    return kp


def _draw(frame, kp, colour):
    shirt, trousers = COLOURS[colour]
    torso = kp[[I("left_shoulder"), I("right_shoulder"), I("right_hip"), I("left_hip")]].astype(np.int32)
    cv2.fillConvexPoly(frame, torso, shirt)
    for side in ("left", "right"):
        a, b = kp[I(f"{side}_hip")], kp[I(f"{side}_ankle")]
        cv2.line(frame, tuple(int(v) for v in a), tuple(int(v) for v in b), trousers, 10)


def _scene(paths):
    """paths: {colour: (T,) x centre or NaN (absent)} -> frames, true per-frame landmarks."""
    frames = np.full((T, H, W, 3), 128, np.uint8)
    kps = {}
    for colour, xs in paths.items():
        kps[colour] = np.full((T, 33, 2), np.nan, np.float32)
        for t, x in enumerate(xs):
            if np.isfinite(x):
                kps[colour][t] = _skeleton(x)
    for t in range(T):  # draw the further-right person first, the other on top
        for colour in sorted(paths, key=lambda c: -np.nan_to_num(paths[c][t], nan=-1e9)):
            if np.isfinite(paths[colour][t]):
                _draw(frames[t], kps[colour][t], colour)
    return frames, kps


def _tracks(pieces):
    """pieces: list of tracks, each a list of (frames, (n, 33, 2) keypoints)."""
    P = len(pieces)
    kp = np.full((P, T, 33, 2), np.nan, np.float32)
    for p, parts in enumerate(pieces):
        for frames, xy in parts:
            kp[p, frames] = xy
    observed = np.isfinite(kp).all((-1, -2))
    conf = np.where(observed[..., None], 1.0, 0.0).astype(np.float32) * np.ones(33, np.float32)
    return PersonTracks(kp, conf, np.zeros((P, T, 33, 3), np.float32), observed, bridged_frames(observed, 15))


def _owner(tracks, truth):
    """(P, T) colour index whose landmarks each track holds, -1 where not observed."""
    names = sorted(truth)
    out = np.full(tracks.observed.shape, -1)
    for p in range(tracks.n_people):
        for t in np.flatnonzero(tracks.observed[p]):
            d = [np.nanmean(np.abs(tracks.keypoints[p, t] - truth[n][t])) if np.isfinite(truth[n][t]).all() else np.inf
                 for n in names]
            out[p, t] = int(np.argmin(d))
    return out


def test_appearance_tells_the_two_people_apart():
    xs = {"red": np.linspace(80, 200, T), "green": np.linspace(400, 280, T)}
    frames, truth = _scene(xs)
    tracks = _tracks([[(np.arange(T), truth["red"])], [(np.arange(T), truth["green"])]])
    d = appearance_descriptors(frames, tracks)
    same = float(np.mean(d[0, :-1] * d[0, 1:], axis=0).sum())
    other = float(np.mean(d[0] * d[1], axis=0).sum())
    assert same > 0.95 and other < 0.5


def test_identities_swapped_at_a_crossing_are_put_back():
    xs = {"red": np.linspace(100, 380, T), "green": np.linspace(380, 100, T)}
    frames, truth = _scene(xs)
    before, after = np.arange(0, 20), np.arange(20, T)  # the tracker swapped them at frame 20
    tracks = _tracks([[(before, truth["red"][before]), (after, truth["green"][after])],
                      [(before, truth["green"][before]), (after, truth["red"][after])]])
    assert (_owner(tracks, truth)[0] == [1] * 20 + [0] * 20).all()  # track 0: red (1) then green (0)
    fixed, stats = relink_tracks(frames, tracks)
    owner = _owner(fixed, truth)
    for p in range(fixed.n_people):
        seen = owner[p][owner[p] >= 0]
        assert len(set(seen.tolist())) == 1  # each track now holds one person
    assert fixed.observed.sum() == tracks.observed.sum() and stats["joined_across_tracks"] >= 2
    off, _ = relink_tracks(frames, tracks, ReidConfig(enabled=False))
    assert (_owner(off, truth) == _owner(tracks, truth)).all()


def test_a_person_who_leaves_and_returns_keeps_one_track():
    red = np.linspace(60, 200, T)
    red[12:28] = np.nan  # out of view (e.g. behind the camera) for 16 frames
    red[28:] = np.linspace(420, 380, T - 28)  # back on the other side
    xs = {"red": red, "green": np.full(T, 250.0)}
    frames, truth = _scene(xs)
    first, second = np.arange(0, 12), np.arange(28, T)
    tracks = _tracks([[(first, truth["red"][first])], [(np.arange(T), truth["green"])],
                      [(second, truth["red"][second])]])
    fixed, stats = relink_tracks(frames, tracks)
    assert fixed.n_people == 2
    owner = _owner(fixed, truth)
    red_tracks = {p for p in range(2) if (owner[p] == 1).any()}  # colours sorted: green 0, red 1
    assert len(red_tracks) == 1 and (owner[red_tracks.pop()] >= 0).sum() == 24


def test_a_lone_observation_of_the_person_behind_moves_to_their_track():
    # red stands in front, green just behind and beside (boxes overlap); while they overlap the
    # detector finds one of them per frame and the tracker puts every find on red's track
    xs = {"red": np.full(T, 200.0), "green": np.full(T, 226.0)}
    frames, truth = _scene(xs)
    green_in_a = np.array([21, 23, 25, 28, 31, 34])  # green found instead of red, on red's track
    red_in_a = np.setdiff1d(np.arange(T), green_in_a)
    green_in_b = np.array([22, 26, 29, 30, 33, 36, 37, 38, 39])
    tracks = _tracks([[(red_in_a, truth["red"][red_in_a]), (green_in_a, truth["green"][green_in_a])],
                      [(green_in_b, truth["green"][green_in_b])]])
    assert not (tracks.observed[0] & tracks.observed[1])[green_in_a].any()
    fixed, stats = relink_tracks(frames, tracks, ReidConfig(move_lone_frames=True))
    owner = _owner(fixed, truth)  # colours sorted: green 0, red 1
    for p in range(fixed.n_people):
        seen = owner[p][owner[p] >= 0]
        assert len(set(seen.tolist())) == 1, f"track {p} holds both people: {owner[p].tolist()}"
    assert fixed.observed.sum() == tracks.observed.sum() and stats["moved_frames"] == len(green_in_a)
    # without the move step (the default) the mixed track stays mixed
    kept, _ = relink_tracks(frames, tracks)
    assert any(len(set(_owner(kept, truth)[p][_owner(kept, truth)[p] >= 0].tolist())) == 2
               for p in range(kept.n_people))


def _shaded(frames, truth, colour, frames_in_shade, factor):
    """The frames with ``colour``'s torso and legs darkened by ``factor`` (the person walked into
    shade or against the light: hue and saturation stay, brightness drops)."""
    out = frames.copy()
    for t in frames_in_shade:
        kp = truth[colour][t]
        box = np.nan_to_num(np.array([kp[:, 0].min() - 8, kp[:, 1].min() - 8, kp[:, 0].max() + 8, kp[:, 1].max() + 8]))
        x0, y0, x1, y1 = np.clip(box, 0, [W, H, W, H]).astype(int)
        patch = out[t, y0:y1, x0:x1].astype(np.float32)
        person = np.abs(patch - 128).max(-1) > 0  # not the grey background
        patch[person] *= factor
        out[t, y0:y1, x0:x1] = patch.astype(np.uint8)
    return out


def test_a_person_who_returns_in_shade_keeps_one_track_with_brightness_left_out():
    red = np.linspace(60, 200, T)
    red[12:28] = np.nan
    red[28:] = np.linspace(420, 380, T - 28)
    frames, truth = _scene({"red": red, "green": np.full(T, 250.0)})
    first, second = np.arange(0, 12), np.arange(28, T)
    frames = _shaded(frames, truth, "red", second, 0.4)  # back, but in shade
    tracks = _tracks([[(first, truth["red"][first])], [(np.arange(T), truth["green"])],
                      [(second, truth["red"][second])]])
    by_brightness, _ = relink_tracks(frames, tracks)
    assert by_brightness.n_people == 3  # the default histograms see someone else
    fixed, stats = relink_tracks(frames, tracks, ReidConfig(value_bins=1))
    assert fixed.n_people == 2
    owner = _owner(fixed, truth)  # colours sorted: green 0, red 1
    for p in range(2):
        assert len(set(owner[p][owner[p] >= 0].tolist())) == 1
    assert sorted((owner == 1).sum(1).tolist()) == [0, 24]


def test_specks_found_now_and_then_are_linked_to_nothing():
    # a pose-like speck in foliage, found by the tile search in a few frames at a time: the same
    # colours at the same place, so appearance and motion would chain the pieces into a track
    frames, truth = _scene({"green": np.full(T, 250.0)})
    runs = [np.arange(s, s + 3) for s in (2, 10, 18, 26, 34)]
    tracks = _tracks([[(r, truth["green"][r])] for r in runs])
    chained, _ = relink_tracks(frames, tracks)
    assert chained.n_people == 1 and chained.observed.sum() == 15
    kept_apart, stats = relink_tracks(frames, tracks, ReidConfig(min_link_frames=5))
    assert kept_apart.n_people == len(runs) and stats["links"] == 0
    # pieces long enough still link
    long_runs = [np.arange(0, 15), np.arange(22, T)]
    whole, _ = relink_tracks(frames, _tracks([[(r, truth["green"][r])] for r in long_runs]),
                             ReidConfig(min_link_frames=5))
    assert whole.n_people == 1


def test_a_track_that_slides_onto_someone_else_is_cut_where_its_appearance_changes():
    # red walks right, green left; green's own track was lost at frame 16, and at frame 20 red's
    # track slid onto green (no other track touches it then, so no contact cut); red is found
    # again, as a new track, from frame 26
    xs = {"red": np.linspace(100, 380, T), "green": np.linspace(380, 100, T)}
    frames, truth = _scene(xs)
    red, slid, green, red_again = np.arange(0, 20), np.arange(20, T), np.arange(0, 17), np.arange(26, T)
    tracks = _tracks([[(red, truth["red"][red]), (slid, truth["green"][slid])], [(green, truth["green"][green])],
                      [(red_again, truth["red"][red_again])]])
    mixed = lambda tr: [p for p in range(tr.n_people) if len(set(_owner(tr, truth)[p][_owner(tr, truth)[p] >= 0].tolist())) > 1]
    plain, _ = relink_tracks(frames, tracks, ReidConfig(appearance_cut=None))
    assert mixed(plain), "without the appearance cut the slid track stays mixed"
    fixed, stats = relink_tracks(frames, tracks, ReidConfig(appearance_cut=0.45))
    assert not mixed(fixed) and fixed.n_people == 2, _owner(fixed, truth).tolist()
    assert fixed.observed.sum() == tracks.observed.sum() and stats["joined_across_tracks"] >= 2


def test_appearance_cuts_only_where_the_appearance_changes():
    from anthrotap.mesh.reid import _appearance_cuts

    xs = {"red": np.linspace(100, 380, T), "green": np.linspace(380, 100, T)}
    frames, truth = _scene(xs)
    first, then = np.arange(0, 20), np.arange(20, T)
    tracks = _tracks([[(first, truth["red"][first]), (then, truth["green"][then])], [(np.arange(T), truth["red"])]])
    desc = appearance_descriptors(frames, tracks)
    assert _appearance_cuts(desc[0], tracks.observed[0], 0.45) == [20]
    assert _appearance_cuts(desc[1], tracks.observed[1], 0.45) == []  # red alone: one appearance, even where green passes in front


def test_a_person_who_walks_into_shade_is_not_cut():
    # red walks into shade at frame 20 (brightness 0.4): the appearance changes, but into nobody
    # else's (green stands apart), so the appearance cut leaves red's track whole
    from anthrotap.mesh.reid import _appearance_cuts, _onto_someone_else

    xs = {"red": np.linspace(60, 200, T), "green": np.full(T, 400.0)}
    frames, truth = _scene(xs)
    frames = _shaded(frames, truth, "red", np.arange(20, T), 0.4)
    tracks = _tracks([[(np.arange(T), truth["red"])], [(np.arange(T), truth["green"])]])
    desc = appearance_descriptors(frames, tracks)
    changes = _appearance_cuts(desc[0], tracks.observed[0], 0.45)
    assert changes == [20]  # it does change
    assert _onto_someone_else(desc, tracks.observed, 0, changes, 30) == []
    fixed, stats = relink_tracks(frames, tracks, ReidConfig(appearance_cut=0.45))
    assert fixed.n_people == 2 and stats["tracklets"] == 2


def _badged(frames, truth, colour, badge, share):
    """The frames with a ``badge``-coloured band across the top ``share`` of ``colour``'s shirt."""
    out = frames.copy()
    for t, kp in enumerate(truth[colour]):
        if np.isfinite(kp).all():
            y0, y1 = kp[I("left_shoulder"), 1], kp[I("left_hip"), 1]
            x0, x1 = kp[I("right_shoulder"), 0], kp[I("left_shoulder"), 0]
            cv2.rectangle(out[t], (int(x0), int(y0)), (int(x1), int(y0 + share * (y1 - y0))), badge, -1)
    return out


def test_a_change_of_look_that_comes_only_a_little_closer_to_someone_is_not_a_slide():
    # red walks into deep shade at frame 20 (0.4 of the brightness: washed out, as the bundled
    # sample's backlit man). Green, standing apart, wears a band of that shaded red over a tenth
    # of the shirt: red's new look is a little closer to green's (0.94) than to red's own before
    # (1.0), which the rule before 2026-12-22 took for a slide onto green. By a margin of 0.1, it is
    # a change into nobody in particular, and red's track stays whole; where green wears the band
    # over 40% of the shirt (0.78), it is a slide
    xs = {"red": np.linspace(60, 200, T), "green": np.full(T, 400.0)}
    frames, truth = _scene(xs)
    frames = _shaded(frames, truth, "red", np.arange(20, T), 0.4)
    shade = tuple(int(0.4 * v) for v in COLOURS["red"][0])
    tracks = _tracks([[(np.arange(T), truth["red"])], [(np.arange(T), truth["green"])]])
    for share, slide in ((0.1, False), (0.4, True)):
        badged = _badged(frames, truth, "green", shade, share)
        _, old = relink_tracks(badged, tracks, ReidConfig(slide_margin=0.0))
        _, new = relink_tracks(badged, tracks, ReidConfig())
        assert old["tracklets"] == 3, "by the old rule, red slid onto green"
        assert new["tracklets"] == (3 if slide else 2), share
