import numpy as np
import pytest

from anthrotap.metrics import (
    compute_tapvid_metrics,
    position_accuracy,
    trajectory_complexity,
    trajectory_complexity_per_track,
    trajectory_diversity,
)

SQUARE = (10, 10)  # isotropic normalisation keeps angles


def track(points):
    return np.asarray(points, float)[None]


class TestComplexity:
    def test_straight_line_is_zero(self):
        X = track([[t, 2 * t] for t in range(10)])
        assert trajectory_complexity(X, np.ones((1, 10), bool), SQUARE) == pytest.approx(0.0)

    def test_circle_at_constant_speed_is_zero(self):
        a = np.linspace(0, 3 * np.pi, 40)
        X = track(np.stack([5 + 3 * np.cos(a), 5 + 3 * np.sin(a)], 1))
        assert trajectory_complexity(X, np.ones((1, 40), bool), SQUARE) == pytest.approx(0.0, abs=1e-9)

    def test_hand_computed_turns(self):
        # u = (1,0), (1,1), (0,1), (1,0): theta = pi/4, pi/4, -pi/2; alpha = 0, -3pi/4
        X = track([[0, 0], [1, 0], [2, 1], [2, 2], [3, 2]])
        assert trajectory_complexity(X, np.ones((1, 5), bool), SQUARE) == pytest.approx(3 * np.pi / 8)

    def test_turning_angles_are_unwrapped(self):
        u0 = np.array([1.0, 0.0])
        rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        u1 = rot(3.0) @ u0
        u2 = rot(-3.0) @ u1  # raw angle -3.0; unwrapped 2*pi - 3.0
        X = track(np.cumsum([[0, 0], u0, u1, u2], axis=0))
        assert trajectory_complexity(X, np.ones((1, 4), bool), SQUARE) == pytest.approx(2 * np.pi - 6.0)

    def test_segments_split_at_occlusion_and_short_runs_ignored(self):
        X = track([[0, 0], [1, 0], [2, 1], [2, 2], [3, 2], [9, 9], [0, 0], [1, 0], [2, 0]])
        vis = np.array([[1, 1, 1, 1, 1, 0, 1, 1, 1]], bool)  # second run has 3 points: ignored
        assert trajectory_complexity(X, vis, SQUARE) == pytest.approx(3 * np.pi / 8)
        assert np.isnan(trajectory_complexity(X[:, 6:], vis[:, 6:], SQUARE))

    def test_mean_over_tracks_with_segments(self):
        X = np.stack([track([[0, 0], [1, 0], [2, 1], [2, 2], [3, 2]])[0], np.zeros((5, 2))])
        vis = np.array([[1] * 5, [1, 0, 1, 0, 1]], bool)
        per = trajectory_complexity_per_track(X, vis, SQUARE)
        assert np.isnan(per[1])
        assert trajectory_complexity(X, vis, SQUARE) == pytest.approx(3 * np.pi / 8)

    def test_all_runs_at_once_equal_the_per_run_reference(self, rng):
        """The vectorised per-track figure equals the mean of _segment_complexity (numpy's unwrap
        per run) over each track's runs of >= 4 points, turns near +-pi included."""
        from anthrotap.metrics import MIN_SEGMENT_POINTS, _segment_complexity, visible_runs

        X = rng.normal(size=(60, 40, 2)).cumsum(1) * 20
        X[::7, ::3] = X[::7, ::3] * -1  # sharp reversals: differences of turns beyond pi
        X[5, 10] = np.nan
        vis = rng.uniform(size=(60, 40)) > 0.25
        vis[3] = False
        got = trajectory_complexity_per_track(X, vis, (480, 640))
        Xn = X / np.array([640, 480])
        ok = vis & np.isfinite(X).all(-1)
        for i in range(60):
            runs = [_segment_complexity(Xn[i, a:b]) for a, b in visible_runs(ok[i]) if b - a >= MIN_SEGMENT_POINTS]
            if runs:
                assert got[i] == pytest.approx(np.mean(runs), rel=1e-12, abs=1e-12)
            else:
                assert np.isnan(got[i])
        assert np.isfinite(got).sum() > 40

    def test_translation_invariant(self, rng):
        X = rng.normal(size=(5, 20, 2)).cumsum(1)
        vis = rng.uniform(size=(5, 20)) > 0.2
        assert trajectory_complexity(X, vis, SQUARE) == pytest.approx(trajectory_complexity(X + [3.0, -7.0], vis, SQUARE))


class TestDiversity:
    def test_identical_motion_from_different_starts_is_zero(self, rng):
        motion = rng.normal(size=(15, 2)).cumsum(0)
        X = motion[None] + rng.uniform(0, 100, (6, 1, 2))
        assert trajectory_diversity(X, np.ones((6, 15), bool), (100, 100)) == pytest.approx(0.0, abs=1e-12)

    def test_two_tracks_by_hand(self):
        X = np.array([[[0, 0], [0, 0], [0, 0]], [[0, 0], [1, 0], [2, 0]]], float)
        # centred tracks equal the raw ones; M' = (0,0), (.5,0), (1,0); MSD = (0 + .25 + 1) / 3 each
        assert trajectory_diversity(X, np.ones((2, 3), bool), (1, 1)) == pytest.approx(np.sqrt(1.25 / 3))

    def test_centres_at_first_visible_point(self):
        X = np.array([[[50, 50], [0, 0], [1, 0]], [[0, 0], [5, 5], [6, 5]]], float)
        vis = np.array([[0, 1, 1], [0, 1, 1]], bool)
        assert trajectory_diversity(X, vis, (1, 1)) == pytest.approx(0.0)

    def test_common_translation_invariant(self, rng):
        X = rng.normal(size=(8, 12, 2)).cumsum(1)
        vis = rng.uniform(size=(8, 12)) > 0.3
        a = trajectory_diversity(X, vis, (1, 1))
        assert a == pytest.approx(trajectory_diversity(X + [5.0, 2.0], vis, (1, 1)))


def naive_tapvid(query_points, gt_occluded, gt_tracks, pred_occluded, pred_tracks, query_mode):
    """Per-point loop written from the TAP-Vid definitions, as an independent reference."""
    B, N, T = gt_occluded.shape
    out = {}
    evals = np.zeros((B, N, T), bool)
    for b in range(B):
        for n in range(N):
            q = int(round(query_points[b, n, 0]))
            for t in range(T):
                evals[b, n, t] = t > q if query_mode == "first" else t != q
    out["occlusion_accuracy"] = np.array([
        sum(pred_occluded[b, n, t] == gt_occluded[b, n, t] for n in range(N) for t in range(T) if evals[b, n, t])
        / evals[b].sum() for b in range(B)])
    pts, jac = [], []
    for th in (1, 2, 4, 8, 16):
        p_b, j_b = [], []
        for b in range(B):
            vis_count = correct = tp = fp = 0
            for n in range(N):
                for t in range(T):
                    if not evals[b, n, t]:
                        continue
                    d = np.hypot(*(pred_tracks[b, n, t] - gt_tracks[b, n, t]))
                    gt_vis, pr_vis = not gt_occluded[b, n, t], not pred_occluded[b, n, t]
                    vis_count += gt_vis
                    correct += gt_vis and d < th
                    tp += gt_vis and d < th and pr_vis
                    fp += pr_vis and (not gt_vis or d >= th)
            p_b.append(correct / vis_count)
            j_b.append(tp / (vis_count + fp))
        out[f"pts_within_{th}"] = np.array(p_b)
        out[f"jaccard_{th}"] = np.array(j_b)
        pts.append(p_b)
        jac.append(j_b)
    out["average_jaccard"] = np.mean(jac, axis=0)
    out["average_pts_within_thresh"] = np.mean(pts, axis=0)
    return out


class TestTapvid:
    def case(self):
        q = np.array([[[0, 10, 10], [0, 0, 0]]], float)
        gt_occ = np.array([[[0, 0, 1], [0, 0, 0]]], bool)
        gt = np.array([[[[10, 10]] * 3, [[0, 0]] * 3]], float)
        pred = np.array([[[[10, 10], [13, 10], [10, 10]], [[0, 0], [0, 0.5], [20, 20]]]], float)
        pred_occ = np.array([[[0, 0, 0], [0, 1, 0]]], bool)
        return q, gt_occ, gt, pred_occ, pred

    def test_hand_checked_first(self):
        m = compute_tapvid_metrics(*self.case(), query_mode="first")
        assert m["occlusion_accuracy"][0] == pytest.approx(0.5)
        for th, frac, jac in [(1, 1 / 3, 0.0), (2, 1 / 3, 0.0), (4, 2 / 3, 0.2), (8, 2 / 3, 0.2), (16, 2 / 3, 0.2)]:
            assert m[f"pts_within_{th}"][0] == pytest.approx(frac)
            assert m[f"jaccard_{th}"][0] == pytest.approx(jac)
        assert m["average_jaccard"][0] == pytest.approx(0.12)
        assert m["average_pts_within_thresh"][0] == pytest.approx(8 / 15)
        assert set(m) == {"occlusion_accuracy", "average_jaccard", "average_pts_within_thresh",
                          *(f"{k}_{t}" for k in ("pts_within", "jaccard") for t in (1, 2, 4, 8, 16))}

    @pytest.mark.parametrize("mode", ["first", "strided"])
    def test_matches_independent_reference(self, rng, mode):
        B, N, T = 3, 20, 12
        q = np.stack([rng.integers(0, T, (B, N)), rng.uniform(0, 256, (B, N)), rng.uniform(0, 256, (B, N))], -1).astype(float)
        gt = rng.uniform(0, 256, (B, N, T, 2))
        pred = gt + rng.normal(0, 6, gt.shape)
        gt_occ = rng.uniform(size=(B, N, T)) < 0.3
        pred_occ = rng.uniform(size=(B, N, T)) < 0.3
        ours = compute_tapvid_metrics(q, gt_occ, gt, pred_occ, pred, mode)
        ref = naive_tapvid(q, gt_occ, gt, pred_occ, pred, mode)
        for key, value in ref.items():
            np.testing.assert_allclose(ours[key], value, rtol=1e-12, err_msg=key)

    def test_trackwise_shape(self):
        m = compute_tapvid_metrics(*self.case(), query_mode="strided", get_trackwise_metrics=True)
        assert m["average_jaccard"].shape == (1, 2)

    def test_unknown_mode(self):
        with pytest.raises(ValueError, match="query_mode"):
            compute_tapvid_metrics(*self.case(), query_mode="last")


def test_position_accuracy_at_256_scale():
    gt = np.zeros((1, 4, 2))
    pred = np.array([[[0.5, 0], [1.5, 0], [5, 0], [40, 0]]])  # 512 px wide -> halve
    acc = position_accuracy(pred, gt, np.ones((1, 4), bool), (256, 512))
    assert [acc[f"delta{k}"] for k in range(5)] == [0.5, 0.5, 0.75, 0.75, 0.75]
    assert acc["delta_avg"] == pytest.approx(0.65) and acc["count"] == 4
