"""A small raster chart renderer (OpenCV): bars, lines, markers, ticks and text on a white canvas.

The dataset summary figure is drawn with it instead of matplotlib, because a filter-only re-run
draws the figure again and matplotlib spent 0.56-0.67 s on it in a warm process (1.4 s for the
first figure of a process) where this takes a few milliseconds; see docs/performance.md.
Colours are RGB tuples; the canvas is RGB.
"""

import math

import cv2
import numpy as np

__all__ = ["Canvas", "Axes", "nice_ticks", "tick_label", "star"]

FONT = cv2.FONT_HERSHEY_SIMPLEX
INK = (30, 30, 30)
GRID = (235, 235, 235)


def nice_ticks(lo: float, hi: float, target: int = 5) -> np.ndarray:
    """Round tick values (steps of 1, 2, 2.5 or 5 times a power of ten) covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo]) if math.isfinite(lo) else np.zeros(0)
    raw = (hi - lo) / max(target, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 2.5, 5, 10) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + step * 1e-9, step)
    return np.round(ticks, 10)


def tick_label(value: float, step: float) -> str:
    """``value`` with as many decimals as the tick step needs."""
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    if step > 0 and abs(step * 10 ** decimals - round(step * 10 ** decimals)) > 1e-6:
        decimals += 1  # 2.5, 0.25, ...
    return f"{value:.{decimals}f}"


class Canvas:
    """An (H, W, 3) uint8 RGB image with text drawing."""

    def __init__(self, width: int, height: int):
        self.image = np.full((height, width, 3), 255, np.uint8)

    def text(self, s: str, x: float, y: float, scale: float = 0.42, colour=INK, align: str = "left",
             valign: str = "baseline", vertical: bool = False) -> None:
        """Text with its anchor at (x, y): ``align`` left/center/right, ``valign`` baseline/center/top;
        ``vertical`` reads bottom to top (rotated 90 degrees), anchored by its centre."""
        (w, h), base = cv2.getTextSize(s, FONT, scale, 1)
        if vertical:
            patch = np.full((h + base + 2, w + 2, 3), 255, np.uint8)
            cv2.putText(patch, s, (1, h + 1), FONT, scale, colour, 1, cv2.LINE_AA)
            patch = np.ascontiguousarray(np.rot90(patch))
            ph, pw = patch.shape[:2]
            self._blit(patch, round(x - pw / 2), round(y - ph / 2))
            return
        dx = {"left": 0, "center": -w / 2, "right": -w}[align]
        dy = {"baseline": 0, "center": h / 2, "top": h}[valign]
        cv2.putText(self.image, s, (round(x + dx), round(y + dy)), FONT, scale, colour, 1, cv2.LINE_AA)

    def _blit(self, patch: np.ndarray, x0: int, y0: int) -> None:
        H, W = self.image.shape[:2]
        ph, pw = patch.shape[:2]
        ax, ay, bx, by = max(x0, 0), max(y0, 0), min(x0 + pw, W), min(y0 + ph, H)
        if ax >= bx or ay >= by:
            return
        view = self.image[ay:by, ax:bx]
        np.minimum(view, patch[ay - y0:by - y0, ax - x0:bx - x0], out=view)  # dark ink over white

    def png(self) -> bytes:
        ok, buf = cv2.imencode(".png", cv2.cvtColor(self.image, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError("OpenCV could not encode the figure as PNG")
        return buf.tobytes()


class Axes:
    """A plot box on a canvas: data -> pixel mapping, frame, ticks, labels, bars, points, lines.

    box : (x0, y0, x1, y1) pixel corners of the plotting area (y grows downwards)."""

    def __init__(self, canvas: Canvas, box: tuple[int, int, int, int], xlim: tuple[float, float],
                 ylim: tuple[float, float]):
        self.c, self.box = canvas, box
        self.xlim = _widen(xlim)
        self.ylim = _widen(ylim)

    def px(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = self.box
        (a, b), (c, d) = self.xlim, self.ylim
        return (x0 + (np.asarray(x, float) - a) / (b - a) * (x1 - x0),
                y1 - (np.asarray(y, float) - c) / (d - c) * (y1 - y0))

    def frame(self, title: str = "", xlabel: str = "", ylabel: str = "", yticks: bool = True,
              xticks: bool = True, grid: bool = True) -> None:
        x0, y0, x1, y1 = self.box
        img = self.c.image
        if yticks:
            ticks = nice_ticks(*self.ylim)
            step = ticks[1] - ticks[0] if len(ticks) > 1 else 1.0
            for v in ticks:
                _, y = self.px(self.xlim[0], v)
                if grid:
                    cv2.line(img, (x0 + 1, round(float(y))), (x1 - 1, round(float(y))), GRID, 1)
                cv2.line(img, (x0 - 4, round(float(y))), (x0, round(float(y))), INK, 1)
                self.c.text(tick_label(v, step), x0 - 7, float(y), 0.36, align="right", valign="center")
        if xticks:
            ticks = nice_ticks(*self.xlim)
            step = ticks[1] - ticks[0] if len(ticks) > 1 else 1.0
            for v in ticks:
                x, _ = self.px(v, self.ylim[0])
                cv2.line(img, (round(float(x)), y1), (round(float(x)), y1 + 4), INK, 1)
                self.c.text(tick_label(v, step), float(x), y1 + 8, 0.36, align="center", valign="top")
        cv2.rectangle(img, (x0, y0), (x1, y1), INK, 1)
        if title:
            self.c.text(title, (x0 + x1) / 2, y0 - 9, 0.5, align="center")
        if xlabel:
            self.c.text(xlabel, (x0 + x1) / 2, y1 + 46, 0.42, align="center")
        if ylabel:
            self.c.text(ylabel, x0 - 52, (y0 + y1) / 2, 0.42, vertical=True)

    @classmethod
    def bar_chart(cls, canvas: Canvas, box: tuple[int, int, int, int], values, labels: list[str], colour,
                  title: str, xlabel: str, ylabel: str, label_scale: float = 0.34) -> "Axes":
        """Bars of ``values`` at x = 0..n-1 under ``labels``, from 0 to 5% above the largest;
        returned for drawing more on it."""
        ax = cls(canvas, box, (-0.6, max(len(values), 1) - 0.4), (0, max(values, default=0) * 1.05 or 1))
        ax.frame(title, xlabel, ylabel, xticks=False)
        ax.bars(values, colour)
        ax.category_labels(labels, scale=label_scale)
        return ax

    def right_ticks(self, ylim: tuple[float, float], label: str = "") -> "Axes":
        """A twin axis sharing x, with its ticks on the right; returned for drawing on it."""
        twin = Axes(self.c, self.box, self.xlim, ylim)
        x0, y0, x1, y1 = self.box
        ticks = nice_ticks(*twin.ylim)
        step = ticks[1] - ticks[0] if len(ticks) > 1 else 1.0
        for v in ticks:
            _, y = twin.px(self.xlim[0], v)
            cv2.line(self.c.image, (x1, round(float(y))), (x1 + 4, round(float(y))), INK, 1)
            self.c.text(tick_label(v, step), x1 + 7, float(y), 0.36, valign="center")
        if label:
            self.c.text(label, x1 + 44, (y0 + y1) / 2, 0.42, vertical=True)
        return twin

    def category_labels(self, labels: list[str], scale: float = 0.34) -> None:
        """Labels under integer x positions 0..n-1: in two staggered rows where one row would
        overlap, and only every k-th one where two rows would too."""
        if not labels:
            return
        x0, _, x1, y1 = self.box
        widest = max(cv2.getTextSize(s, FONT, scale, 1)[0][0] for s in labels) + 6
        room = (x1 - x0) / len(labels)
        rows = 1 if widest <= room else 2
        every = max(1, math.ceil(widest / (room * rows)))
        for j, i in enumerate(range(0, len(labels), every)):
            x, _ = self.px(i, self.ylim[0])
            drop = 13 * (j % rows)
            cv2.line(self.c.image, (round(float(x)), y1), (round(float(x)), y1 + 4 + drop), INK, 1)
            self.c.text(labels[i], float(x), y1 + 8 + drop, scale, align="center", valign="top")

    def bars(self, values, colour, width: float = 0.8) -> None:
        """Bars at x = 0..n-1 from y = 0 (clipped to the box)."""
        img = self.c.image
        x0, y0, x1, y1 = self.box
        for i, v in enumerate(values):
            if not np.isfinite(v) or v == 0:
                continue
            a, top = self.px(i - width / 2, v)
            b, base = self.px(i + width / 2, 0.0)
            ya, yb = sorted((float(top), float(base)))
            pa, pb = max(round(float(a)), x0 + 1), min(round(float(b)), x1 - 1)
            qa, qb = max(round(ya), y0 + 1), min(round(yb), y1 - 1)
            if pa <= pb and qa <= qb:
                cv2.rectangle(img, (pa, qa), (pb, qb), colour, -1)

    def points(self, x, y, colour, marker: str = "o", size: int = 6, alpha: float = 1.0,
               join: bool = False) -> None:
        """Markers (``o`` filled circle, ``s`` square, ``*`` star) at finite points inside the box;
        ``join`` draws a line through them first; ``alpha`` < 1 blends them over the canvas."""
        X, Y = self.px(x, y)
        X, Y = np.atleast_1d(X), np.atleast_1d(Y)
        ok = np.isfinite(X) & np.isfinite(Y)
        x0, y0, x1, y1 = self.box
        ok &= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        pts = np.round(np.stack([X[ok], Y[ok]], 1)).astype(np.int32)
        target = self.c.image if alpha >= 1 else self.c.image.copy()
        if join and len(pts) > 1:
            cv2.polylines(target, [pts], False, colour, 1, cv2.LINE_AA)
        for px, py in pts:
            if marker == "s":
                cv2.rectangle(target, (px - size // 2, py - size // 2), (px + size // 2, py + size // 2), colour, -1)
            elif marker == "*":
                cv2.fillPoly(target, [star(px, py, size)], colour, cv2.LINE_AA)
            else:
                cv2.circle(target, (int(px), int(py)), max(1, size // 2), colour, -1, cv2.LINE_AA)
        if alpha < 1:
            cv2.addWeighted(target, alpha, self.c.image, 1 - alpha, 0, dst=self.c.image)

    def legend(self, entries: list[tuple[str, tuple, str]], scale: float = 0.34) -> None:
        """A framed legend in the box's upper right corner: (label, colour, marker) per row,
        markers as in :meth:`points`."""
        x1, y0 = self.box[2], self.box[1]
        width = max(cv2.getTextSize(s, FONT, scale, 1)[0][0] for s, _, _ in entries) + 36
        cv2.rectangle(self.c.image, (x1 - 6 - width, y0 + 6), (x1 - 6, y0 + 14 + 17 * len(entries)), (200, 200, 200), 1)
        for i, (label, colour, marker) in enumerate(entries):
            x, y = x1 - width + 7, y0 + 19 + 17 * i
            if marker == "*":
                cv2.fillPoly(self.c.image, [star(x, y, 8)], colour, cv2.LINE_AA)
            elif marker == "s":
                cv2.rectangle(self.c.image, (x - 4, y - 4), (x + 4, y + 4), colour, -1)
            else:
                cv2.circle(self.c.image, (x, y), 3, colour, -1, cv2.LINE_AA)
            self.c.text(label, x + 12, y, scale, valign="center")

    def annotate(self, s: str, x: float, y: float, dx: int = 5, dy: int = -5, scale: float = 0.34) -> None:
        X, Y = self.px(x, y)
        if np.isfinite(X) and np.isfinite(Y):
            self.c.text(s, float(X) + dx, float(Y) + dy, scale)


def _widen(lim: tuple[float, float]) -> tuple[float, float]:
    a, b = (float(v) for v in lim)
    if not (math.isfinite(a) and math.isfinite(b)):
        return (0.0, 1.0)
    if b <= a:
        return (a - 0.5, a + 0.5) if a else (0.0, 1.0)
    return (a, b)


def star(x: int, y: int, size: int) -> np.ndarray:
    """(10, 2) int32 vertices of a five-pointed star of outer radius ``size`` around (x, y)."""
    k = np.arange(10)
    r = np.where(k % 2 == 0, size, size * 0.42)
    a = -np.pi / 2 + k * np.pi / 5
    return np.round(np.stack([x + r * np.cos(a), y + r * np.sin(a)], 1)).astype(np.int32)
