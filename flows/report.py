"""Run reports: the per-video table row and markdown (with an overlay still), the dataset summary."""

import base64
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = ["video_row", "video_report", "dataset_summary", "write_dataset_summary", "overlay_still_png",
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


def overlay_still_png(video_path, width: int = 480) -> bytes | None:
    """PNG bytes of the middle frame of an overlay video (None if unreadable)."""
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
    ok, png = cv2.imencode(".png", frame)
    return png.tobytes() if ok else None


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
    png = overlay_still_png(still) if still else None
    if png:
        lines += [f"![overlay still](data:image/png;base64,{base64.b64encode(png).decode()})", ""]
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
    people = np.concatenate([np.asarray(r["people_per_frame"], int) for r in rows]) if rows else np.zeros(0, int)
    stages = sorted({s for r in rows for s in r["seconds"]})
    return {
        "videos_done": len(rows), "failed": failures, "skipped_files": len(skipped),
        "complexity": float(np.average(comp[ok], weights=weights[ok])) if ok.any() else float("nan"),
        "diversity": float(np.nanmean([r["diversity"] for r in rows])) if rows else float("nan"),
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
    run beside the paper's datasets."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["videos"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 8), dpi=90)
    hist = summary["people_per_frame_histogram"]
    ax[0, 0].bar(range(len(hist)), hist, color="#4c72b0")
    ax[0, 0].set(title="people per frame", xlabel="people with a mesh", ylabel="frames")
    ax[0, 0].set_xticks(range(len(hist)))
    lengths = summary["track_length_histogram"]
    if lengths["counts"]:
        edges = lengths["bins"]
        labels = [f"{a}-{b - 1}" if b < 1 << 29 else f">={a}" for a, b in zip(edges[:-1], edges[1:])]
        ax[0, 1].bar(labels, lengths["counts"], color="#55a868")
        ax[0, 1].tick_params(axis="x", labelrotation=30, labelsize=8)
    ax[0, 1].set(title="exported tracks by labelled-visible frames", xlabel="frames", ylabel="tracks")
    names = [r["name"] for r in rows]
    x = np.arange(len(rows))
    ax[1, 0].bar(x, [r["labelled_points"] for r in rows], color="#8172b2")
    ax[1, 0].set(title="labelled points and kept share per video", ylabel="labelled points")
    ax[1, 0].set_xticks(x, names, rotation=30, ha="right", fontsize=7)
    share = ax[1, 0].twinx()
    share.plot(x, [r["tracks_kept"] / r["tracks"] if r["tracks"] else 0.0 for r in rows], "o-", color="#c44e52")
    share.set(ylabel="kept share", ylim=(0, 1))
    sc = ax[1, 1]
    for name, (c, d) in PAPER_DATASETS.items():
        sc.scatter(c, d, marker="s", color="grey")
        sc.annotate(name, (c, d), textcoords="offset points", xytext=(4, 4), fontsize=8)
    comp = [r["complexity"] for r in rows]
    div = [r["diversity"] for r in rows]
    sc.scatter(comp, div, s=12, color="#dd8452", alpha=0.6, label="videos of this run")
    if np.isfinite(summary["complexity"]) and np.isfinite(summary["diversity"]):
        sc.scatter(summary["complexity"], summary["diversity"], marker="*", s=200, color="#dd8452", label="this run")
    sc.set(title="trajectory complexity vs diversity", xlabel="complexity", ylabel="diversity")
    sc.legend(fontsize=8, loc="upper right")  # "best" searches the plot for a place: slow
    # fixed margins (tight_layout measured every text: half the figure's cost)
    fig.subplots_adjust(left=0.07, right=0.93, bottom=0.13, top=0.95, wspace=0.38, hspace=0.42)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _figure_inputs_digest(summary: dict) -> str:
    """SHA-256 of what :func:`summary_figure_png` draws (not the run's seconds or cache hits)."""
    import hashlib

    rows = [{k: r.get(k) for k in ("name", "labelled_points", "tracks_kept", "tracks", "complexity", "diversity")}
            for r in summary["videos"]]
    drawn = {"rows": rows, "people": summary["people_per_frame_histogram"],
             "lengths": summary["track_length_histogram"], "complexity": summary["complexity"],
             "diversity": summary["diversity"], "paper": PAPER_DATASETS}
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
