"""The dataset summary figure (OpenCV renderer): bars, markers and ticks land where the data put
them, read back from the PNG's pixels."""

import math

import cv2
import numpy as np
import pytest

from flows.figure import Axes, Canvas, nice_ticks, tick_label
from flows.report import summary_figure_png

BLUE, RED = (76, 114, 176), (196, 78, 82)


def _summary(people, kept=(0.4,), points=(17800,)):
    rows = [{"name": f"clip{i}", "labelled_points": p, "tracks_kept": round(k * 500), "tracks": 500,
             "complexity": 0.5 + 0.1 * i, "diversity": 0.09} for i, (k, p) in enumerate(zip(kept, points))]
    return {"videos": rows, "people_per_frame_histogram": list(people),
            "track_length_histogram": {"bins": [4, 8, 16, 1 << 30], "counts": [32, 55, 118]},
            "complexity": 0.55, "diversity": 0.09}


def _decode(png: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _columns_of(image, colour, region):
    """Per run of columns holding ``colour`` inside region (x0, y0, x1, y1): (first x, last x,
    pixel rows of the colour in its middle column)."""
    x0, y0, x1, y1 = region
    hit = (image[y0:y1, x0:x1] == colour).all(-1)
    cols = hit.any(0)
    runs, start = [], None
    for x, on in enumerate(np.append(cols, False)):
        if on and start is None:
            start = x
        elif not on and start is not None:
            mid = (start + x - 1) // 2
            runs.append((x0 + start, x0 + x - 1, int(hit[:, mid].sum())))
            start = None
    return runs


@pytest.mark.parametrize("lo, hi", [(0, 146), (0, 1), (0.17, 1.25), (0, 17800), (0.0073, 0.16), (-3, 7)])
def test_nice_ticks_are_round_and_cover_the_range(lo, hi):
    ticks = nice_ticks(lo, hi)
    assert 3 <= len(ticks) <= 11
    step = ticks[1] - ticks[0]
    np.testing.assert_allclose(np.diff(ticks), step)
    mantissa = step / 10 ** math.floor(math.log10(step))
    assert any(abs(mantissa - m) < 1e-9 for m in (1, 2, 2.5, 5))
    assert lo <= ticks[0] < lo + step and hi - step < ticks[-1] <= hi + 1e-9


def test_tick_labels_carry_the_step_decimals():
    assert [tick_label(v, 50) for v in (0, 50, 100)] == ["0", "50", "100"]
    assert tick_label(0.2, 0.2) == "0.2" and tick_label(0.25, 0.25) == "0.25" and tick_label(2.5, 2.5) == "2.5"


def test_people_bars_have_the_heights_of_the_histogram():
    """People per frame [0, 43, 44, 13]: three bars whose pixel heights stand as 43 : 44 : 13,
    none for the empty bin, in the order of the bins."""
    image = _decode(summary_figure_png(_summary([0, 43, 44, 13])))
    assert image.shape == (720, 990, 3)
    runs = _columns_of(image, BLUE, (0, 0, 495, 360))
    assert len(runs) == 3
    heights = np.array([h for _, _, h in runs], float)
    scale = heights[1] / 44
    np.testing.assert_allclose(heights, np.array([43, 44, 13]) * scale, atol=1.5)
    # the tallest bar reaches 1/1.05 of the box height (the axis leaves 5% above it)
    assert heights[1] == pytest.approx((282 - 40 - 1) / 1.05, abs=2)
    centres = [(a + b) / 2 for a, b, _ in runs]
    gaps = np.diff(centres)
    np.testing.assert_allclose(gaps, gaps[0], atol=1)  # bins 1, 2, 3 equally spaced
    assert centres[0] - gaps[0] > 75  # bin 0 lies left of the first bar, inside the box


def test_kept_share_markers_sit_at_their_share():
    """Kept shares 0.2 and 0.8 on the right axis (0 at the box bottom, 1 at its top)."""
    image = _decode(summary_figure_png(_summary([1, 2], kept=(0.2, 0.8), points=(1000, 3000))))
    box_top, box_bottom = 385, 627
    red = (np.abs(image.astype(int) - RED).sum(-1) < 40).astype(np.uint8)
    red[:box_top] = 0
    red[box_bottom + 1:] = 0
    red[:, 495:] = 0
    dots = cv2.morphologyEx(red, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))  # the 1-px joining line goes
    n, _, _, centres = cv2.connectedComponentsWithStats(dots)
    assert n - 1 == 2
    centres = centres[1:][np.argsort(centres[1:, 0])]
    for share, (_, y) in zip((0.2, 0.8), centres):
        assert y == pytest.approx(box_bottom - share * (box_bottom - box_top), abs=1.5)


def test_axes_map_data_to_the_box_and_clip_bars():
    canvas = Canvas(200, 100)
    ax = Axes(canvas, (20, 10, 180, 90), (0, 10), (0, 1))
    x, y = ax.px([0, 10, 5], [0, 1, 0.5])
    np.testing.assert_allclose(x, [20, 180, 100])
    np.testing.assert_allclose(y, [90, 10, 50])
    ax.bars([5.0], (0, 0, 255), width=100)  # far wider and taller than the box: clipped inside it
    blue = (canvas.image == (0, 0, 255)).all(-1)
    ys, xs = np.nonzero(blue)
    assert xs.min() >= 21 and xs.max() <= 179 and ys.min() >= 11 and ys.max() <= 89


def test_an_empty_run_still_draws_the_paper_datasets():
    empty = {"videos": [], "people_per_frame_histogram": [], "track_length_histogram": {"bins": [], "counts": []},
             "complexity": float("nan"), "diversity": float("nan")}
    image = _decode(summary_figure_png(empty))
    grey = (image == (128, 128, 128)).all(-1)
    squares = cv2.morphologyEx(grey[:, 495:].astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, _ = cv2.connectedComponents(squares)  # anti-aliased text has a few pixels of that grey; no 5x5 block
    assert n - 1 == 4  # four dataset squares


def test_a_figure_drawn_by_other_code_is_drawn_again(tmp_path, monkeypatch):
    """summary.png is kept on a re-run only when both its inputs and the drawing code are the same."""
    import json

    from flows import report

    summary = _summary([0, 43, 44, 13])
    report.write_dataset_summary(tmp_path, summary)
    png, side = tmp_path / "summary.png", tmp_path / "summary.png.key"
    first = (png.stat().st_ino, json.loads(side.read_text())["from"])
    report.write_dataset_summary(tmp_path, summary)
    assert (png.stat().st_ino, json.loads(side.read_text())["from"]) == first  # same inputs, same code: kept
    monkeypatch.setattr(report, "_figure_code_digest", lambda: "another renderer")
    report.write_dataset_summary(tmp_path, summary)
    again = (png.stat().st_ino, json.loads(side.read_text())["from"])
    assert again[0] != first[0] and again[1] != first[1]
    assert _decode(png.read_bytes()).shape == (720, 990, 3)


def test_a_run_of_untrainable_videos_summarises_without_warnings():
    """Videos too short for any diversity (NaN each): the dataset's diversity is NaN, and the run's
    log gets no numpy 'Mean of empty slice' warning."""
    import warnings

    from flows.report import dataset_summary

    row = {"name": "short", "complexity_tracks": 0, "complexity": float("nan"), "diversity": float("nan"),
           "people_per_frame": [1, 2, 2], "seconds": {"decode": 0.1}, "tracks": 10, "tracks_kept": 0,
           "tracks_exported": 0, "labelled_points": 0,
           "track_length_histogram": {"bins": [4, 8], "counts": [0]}, "trainable": False,
           "not_trainable_reason": "3 frames < 95", "cache_hit": {"decode": False}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        summary = dataset_summary([row, dict(row, name="short2")], [], [], 1.0)
    assert math.isnan(summary["diversity"]) and math.isnan(summary["complexity"])
    assert summary["people_per_frame_histogram"] == [0, 2, 4] and len(summary["not_trainable"]) == 2
    mixed = dataset_summary([row, dict(row, name="long", diversity=0.2)], [], [], 1.0)
    assert mixed["diversity"] == pytest.approx(0.2)  # the mean of the videos that have one
