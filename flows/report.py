"""Run reports: the per-video table row and markdown (with an overlay still), the dataset summary."""

import base64
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = ["video_row", "video_report", "dataset_summary", "write_dataset_summary", "overlay_still_jpeg",
           "summary_figure_png", "PAPER_DATASETS"]

#: Trajectory complexity / diversity of datasets in the paper (Table 1), for the summary plot.
PAPER_DATASETS = {"Anthro-LD": (1.2492, 0.1008), "Kubric": (0.1772, 0.1165), "PointOdyssey": (0.5222, 0.1597),
                  "DriveTrack": (0.4396, 0.0073)}


def video_row(s: dict) -> dict:
    """One table row of the UI's per-video table."""
    kept = s["tracks_kept"] / s["tracks"] if s["tracks"] else 0.0
    row = {"video": s["name"], "frames": s["frames"], "people": s["people"], "tracks": s["tracks"],
           "kept share": round(kept, 3), "exported": s["tracks_exported"], "labelled points": s["labelled_points"],
           "trainable": "yes" if s["trainable"] else f"no: {s['not_trainable_reason']}",
           "complexity": round(s["complexity"], 4), "diversity": round(s["diversity"], 4)}
    for stage, sec in s["seconds"].items():
        row[f"{stage} s"] = sec
    row["cache"] = ", ".join(f"{k}:{'hit' if v else 'miss'}" for k, v in s["cache_hit"].items())
    return row


def overlay_still_jpeg(video_path, width: int = 480, quality: int = 90) -> bytes | None:
    """JPEG bytes of the middle frame of an overlay video (None if unreadable). A video frame
    as JPEG is ~45 kB where PNG took ~240 kB (480x270, Sports2D), and the UI's artifact request
    carries it on every run."""
    cap = cv2.VideoCapture(str(video_path))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.set(cv2.CAP_PROP_POS_FRAMES, max(n // 2, 0))
        ok, frame = cap.read()
    finally:
        cap.release()
    if not ok:
        return None
    scale = width / frame.shape[1]
    frame = cv2.resize(frame, (width, max(1, round(frame.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return jpeg.tobytes() if ok else None


def video_report(s: dict) -> None:
    """Markdown artifact of one video: figures, an overlay still (data URI, renders offline), links."""
    from prefect.artifacts import create_markdown_artifact

    outputs = s["outputs"]
    lines = [f"## {s['name']}", "",
             f"{s['frames']} frames, {s['people']} people, {s['tracks_kept']}/{s['tracks']} tracks kept, "
             f"{s['tracks_exported']} exported with {s['labelled_points']} labelled points, "
             f"complexity {s['complexity']:.4f}, diversity {s['diversity']:.4f}", ""]
    if not s["trainable"]:
        lines += [f"**Not trainable**: {s['not_trainable_reason']} (no `labels/` file written)", ""]
    still = outputs.get("mesh_overlay") or outputs.get("overlay")
    jpeg = overlay_still_jpeg(still) if still else None
    if jpeg:
        lines += [f"![overlay still](data:image/jpeg;base64,{base64.b64encode(jpeg).decode()})", ""]
    for key in ("labels", "video", "overlay", "mesh_overlay", "tapvid"):
        if key in outputs:
            lines.append(f"- {key}: [{Path(outputs[key]).name}](file://{Path(outputs[key]).resolve()})")
    lines.append("- stages: " + ", ".join(f"{k} {v:.1f} s ({'hit' if s['cache_hit'][k] else 'computed'})"
                                          for k, v in s["seconds"].items()))
    key = "video-" + "".join(c if c.isalnum() else "-" for c in s["name"].lower())[:60]
    create_markdown_artifact(key=key.strip("-"), markdown="\n".join(lines), description=f"report of {s['name']}")


def dataset_summary(rows: list[dict], failures: list[dict], skipped: list[str], seconds: float) -> dict:
    """Dataset figures: complexity (the mean over every trajectory with a visible segment of at
    least 4 frames, i.e. videos weighted by their count of such trajectories), diversity (mean of
    videos, as the paper defines it), people per frame histogram, tracks kept / exported,
    labelled points, exported track lengths, videos that are not trainable, time and cache hits
    per stage."""
    weights = np.array([r["complexity_tracks"] for r in rows], float)
    comp = np.array([r["complexity"] for r in rows], float)
    ok = np.isfinite(comp) & (weights > 0)
    div = np.array([r["diversity"] for r in rows], float)
    div = div[np.isfinite(div)]  # videos too short for a diversity have none
    people = np.concatenate([np.asarray(r["people_per_frame"], int) for r in rows]) if rows else np.zeros(0, int)
    stages = sorted({s for r in rows for s in r["seconds"]})
    return {
        "videos_done": len(rows), "failed": failures, "skipped_files": len(skipped),
        "complexity": float(np.average(comp[ok], weights=weights[ok])) if ok.any() else float("nan"),
        "diversity": float(div.mean()) if div.size else float("nan"),
        "people_per_frame_histogram": np.bincount(people).tolist() if people.size else [],
        "tracks": int(sum(r["tracks"] for r in rows)), "tracks_kept": int(sum(r["tracks_kept"] for r in rows)),
        "tracks_exported": int(sum(r["tracks_exported"] for r in rows)),
        "labelled_points": int(sum(r["labelled_points"] for r in rows)),
        "track_length_histogram": _sum_histograms([r["track_length_histogram"] for r in rows]),
        "not_trainable": [{"name": r["name"], "reason": r["not_trainable_reason"]} for r in rows if not r["trainable"]],
        "seconds_per_stage": {s: round(sum(r["seconds"].get(s, 0.0) for r in rows), 3) for s in stages},
        "cache_hits": int(sum(sum(r["cache_hit"].values()) for r in rows)),
        "stage_runs": int(sum(len(r["cache_hit"]) for r in rows)),
        "wall_seconds": round(seconds, 3), "videos": rows,
    }


def _sum_histograms(hists: list[dict]) -> dict:
    if not hists:
        return {"bins": [], "counts": []}
    return {"bins": hists[0]["bins"], "counts": np.sum([h["counts"] for h in hists], axis=0).astype(int).tolist()}


def summary_figure_png(summary: dict) -> bytes:
    """PNG of the dataset summary: people per frame (the paper's histogram), exported track
    lengths, labelled points and kept share per video, and complexity against diversity with this
    run beside the paper's datasets. Drawn with OpenCV (:mod:`flows.figure`): a filter-only
    re-run draws it again, and matplotlib took 0.6 s of such a run for this figure."""
    from .figure import Axes, Canvas

    rows = summary["videos"]
    canvas = Canvas(990, 720)
    left, right, top, bottom = (75, 430), (570, 925), (40, 282), (385, 627)

    hist = summary["people_per_frame_histogram"]
    Axes.bar_chart(canvas, (left[0], top[0], left[1], top[1]), hist, [str(i) for i in range(len(hist))],
                   (76, 114, 176), "people per frame", "people with a mesh", "frames")

    edges = summary["track_length_histogram"]["bins"]
    labels = [f"{a}-{b - 1}" if b < 1 << 29 else f">={a}" for a, b in zip(edges[:-1], edges[1:])]
    Axes.bar_chart(canvas, (right[0], top[0], right[1], top[1]), summary["track_length_histogram"]["counts"], labels,
                   (85, 168, 104), "exported tracks by labelled-visible frames", "frames", "tracks", label_scale=0.32)

    ax = Axes.bar_chart(canvas, (left[0], bottom[0], left[1], bottom[1]), [r["labelled_points"] for r in rows],
                        [r["name"][-18:] for r in rows], (129, 114, 178), "labelled points and kept share per video",
                        "", "labelled points", label_scale=0.3)
    share = ax.right_ticks((0, 1), "kept share")
    share.points(np.arange(len(rows)), [r["tracks_kept"] / r["tracks"] if r["tracks"] else 0.0 for r in rows],
                 (196, 78, 82), size=7, join=True)

    comp = np.array([r["complexity"] for r in rows], float)
    div = np.array([r["diversity"] for r in rows], float)
    xs = np.concatenate([[c for c, _ in PAPER_DATASETS.values()], comp, [summary["complexity"]]])
    ys = np.concatenate([[d for _, d in PAPER_DATASETS.values()], div, [summary["diversity"]]])
    xs, ys = xs[np.isfinite(xs)], ys[np.isfinite(ys)]
    pad_x, pad_y = 0.08 * (xs.max() - xs.min() or 1), 0.08 * (ys.max() - ys.min() or 0.1)
    sc = Axes(canvas, (right[0], bottom[0], right[1], bottom[1]), (xs.min() - pad_x, xs.max() + pad_x),
              (max(0.0, ys.min() - pad_y), ys.max() + pad_y))
    sc.frame("trajectory complexity vs diversity", "complexity", "diversity")
    for name, (c, d) in PAPER_DATASETS.items():
        sc.points(c, d, (128, 128, 128), marker="s", size=8)
        sc.annotate(name, c, d)
    orange = (221, 132, 82)
    sc.points(comp, div, orange, size=6, alpha=0.6)
    if np.isfinite(summary["complexity"]) and np.isfinite(summary["diversity"]):
        sc.points(summary["complexity"], summary["diversity"], orange, marker="*", size=11)
    sc.legend([("videos of this run", orange, "o"), ("this run", orange, "*")])
    return canvas.png()


def _figure_code_digest() -> str:
    """Fingerprint of the code that draws the figure (:func:`summary_figure_png`, its helpers,
    :mod:`flows.figure`, the OpenCV and numpy versions), so that a figure drawn by other code is
    drawn again (computed once per process by :func:`storage.keys.code_fingerprint`)."""
    from storage.keys import code_fingerprint

    return code_fingerprint(__name__, "summary_figure_png", ("flows",))["digest"]


def _figure_inputs_digest(summary: dict) -> str:
    """SHA-256 of what :func:`summary_figure_png` draws (not the run's seconds or cache hits) and
    of the code that draws it."""
    import hashlib

    rows = [{k: r.get(k) for k in ("name", "labelled_points", "tracks_kept", "tracks", "complexity", "diversity")}
            for r in summary["videos"]]
    drawn = {"rows": rows, "people": summary["people_per_frame_histogram"],
             "lengths": summary["track_length_histogram"], "complexity": summary["complexity"],
             "diversity": summary["diversity"], "paper": PAPER_DATASETS, "code": _figure_code_digest()}
    return hashlib.sha256(json.dumps(drawn, sort_keys=True, default=str).encode()).hexdigest()


def write_dataset_summary(output_root: Path, summary: dict, stem: str = "summary") -> Path:
    """``<stem>.json`` and ``<stem>.png`` (:func:`summary_figure_png`) in the output root
    (``summary``, or ``summary.shard-<i>-of-<n>`` for a shard of a sharded run).

    The figure is drawn again only when what it shows changed: its sidecar ``summary.png.key``
    holds the digest of the figure's inputs and the PNG's checksum (a cached re-run keeps it)."""
    from anthrotap.export import _staged
    from storage.keys import file_digest

    path = Path(output_root) / f"{stem}.json"
    with _staged(path) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    png, side = path.with_suffix(".png"), path.with_suffix(".png.key")
    digest = _figure_inputs_digest(summary)
    try:
        kept = json.loads(side.read_text())
        fresh = png.is_file() and kept.get("from") == digest and kept.get("sha256") == file_digest(png)
    except (OSError, ValueError, AttributeError):
        fresh = False
    if not fresh:
        with _staged(png) as tmp:
            tmp.write_bytes(summary_figure_png(summary))
        with _staged(side) as tmp:
            tmp.write_text(json.dumps({"from": digest, "sha256": file_digest(png)}))
    return path
