"""Run reports: the per-video table row and markdown (with an overlay still), the dataset summary."""

import base64
import json
from pathlib import Path

import cv2
import numpy as np

__all__ = ["video_row", "video_report", "dataset_summary", "write_dataset_summary", "overlay_still_png"]


def video_row(s: dict) -> dict:
    """One table row of the UI's per-video table."""
    kept = s["tracks_kept"] / s["tracks"] if s["tracks"] else 0.0
    row = {"video": s["name"], "frames": s["frames"], "people": s["people"], "tracks": s["tracks"],
           "kept share": round(kept, 3), "complexity": round(s["complexity"], 4), "diversity": round(s["diversity"], 4)}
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
             f"complexity {s['complexity']:.4f}, diversity {s['diversity']:.4f}", ""]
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
    """Dataset figures: complexity (track-weighted mean of videos), diversity (mean of videos, as
    the paper defines it), people per frame histogram, tracks, time and cache hits per stage."""
    weights = np.array([r["tracks_kept"] for r in rows], float)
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
        "seconds_per_stage": {s: round(sum(r["seconds"].get(s, 0.0) for r in rows), 3) for s in stages},
        "cache_hits": int(sum(sum(r["cache_hit"].values()) for r in rows)),
        "stage_runs": int(sum(len(r["cache_hit"]) for r in rows)),
        "wall_seconds": round(seconds, 3), "videos": rows,
    }


def write_dataset_summary(output_root: Path, summary: dict) -> Path:
    from anthrotap.export import _staged

    path = Path(output_root) / "summary.json"
    with _staged(path) as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=str))
    return path
