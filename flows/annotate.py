"""Flow ``annotate``: annotate many videos, one subflow each (a run of one video has its stage
tasks directly under it); one failing video is reported and the others complete. Stage results
come from / go to the Zarr cache, so a re-run resumes and a change of filter settings recomputes
only filtering and what follows.

No ``from __future__ import annotations`` here: Prefect reads the pydantic parameter types.
"""

import functools
import time
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.artifacts import create_markdown_artifact, create_progress_artifact, create_table_artifact, update_progress_artifact
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.utilities.annotations import quote
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from anthrotap.annotate import AnnotateConfig
from anthrotap.sources import LETSDANCE_FPS, VideoSource, discover_inputs, discover_letsdance
from storage import open_cache
from tasks.stages import decode, export, filtering, mesh_recovery, metrics, optical_flow, projection, visibility

from .report import dataset_summary, video_report, video_row, write_dataset_summary

__all__ = ["AnnotateParameters", "annotate", "annotate_sources", "annotate_one"]

STAGES = ("decode", "mesh_recovery", "projection", "visibility", "flow", "filtering", "metrics", "export")


class AnnotateParameters(BaseModel):
    """Parameters of a dataset run."""

    model_config = ConfigDict(extra="forbid")

    inputs: list[str] = Field(default_factory=list, description="video files or frame folders")
    letsdance_root: str | None = Field(None, description="a Let's Dance root (rgb/<category>/<clip>_<NNNN>.jpg)")
    letsdance_fps: float = Field(LETSDANCE_FPS, gt=0, description="frame rate of the Let's Dance root's frames (and of "
                                 "the mp4s written for them); AnthroTAP's training code reads Let's Dance at 10 fps")
    tapvid: bool = Field(False, description="also write TAP-Vid pickles: one per clip and tapvid_dataset.pkl for the run")
    output_root: str = "outputs/letsdance"
    cache_root: str = ".cache/stages"
    config: AnnotateConfig = AnnotateConfig()
    concurrency: int = Field(2, ge=1, le=16, description="stage tasks of one video run in parallel up to this "
                                                         "(flow beside mesh recovery)")
    force: list[str] = Field(default_factory=list, description=f"stages to recompute even if cached, and the stages "
                                                                f"after them: {STAGES}")
    max_videos: int | None = Field(None, ge=1, description="only the first videos (sorted by name)")
    workers: int = Field(0, ge=0, le=64, description="0: videos one after another (a subflow each, when there "
                                                     "are several); n: videos fanned out over n Dask worker "
                                                     "processes on this machine")
    dask_address: str | None = Field(None, description="address of a running Dask scheduler (tcp://host:8786): videos "
                                     "fan out to its workers instead (use an object-store cache_root/output_root "
                                     "that every worker reaches, e.g. s3://bucket/prefix)")
    shard: int = Field(0, ge=0, description="annotate only this shard of the inputs (0 .. num_shards-1)")
    num_shards: int = Field(1, ge=1, le=100000, description="split the inputs into this many shards by a stable hash "
                                                            "of each video's name (one flow run or machine per shard)")

    @model_validator(mode="after")
    def _shard_in_range(self):
        if self.shard >= self.num_shards:
            raise ValueError(f"shard {self.shard} is not below num_shards {self.num_shards}")
        return self

    @field_validator("force")
    @classmethod
    def _known_stages(cls, value: list[str]) -> list[str]:
        unknown = sorted(set(value) - set(STAGES))
        if unknown:
            raise ValueError(f"unknown stages {unknown}; expected any of {list(STAGES)}")
        return value


def _sources(params: AnnotateParameters) -> tuple[list[VideoSource], list[str]]:
    sources, skipped = discover_inputs(params.inputs), []
    if params.letsdance_root:
        found, skipped = discover_letsdance(params.letsdance_root, params.letsdance_fps)
        sources += found
    if params.num_shards > 1:
        sources = [s for s in sources if shard_of(s.name, params.num_shards) == params.shard]
    return (sources[: params.max_videos] if params.max_videos else sources), skipped


def shard_of(name: str, num_shards: int) -> int:
    """The shard of a video: a stable hash of its name, so a video keeps its shard when the dataset
    grows or is listed in another order."""
    import hashlib

    return int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "big") % num_shards


@flow(name="annotate-video", flow_run_name="{source.name}", task_runner=ThreadPoolTaskRunner(max_workers=2))
def annotate_one(source: VideoSource, params: AnnotateParameters) -> dict:
    """All stages of one video; returns its summary row (stage timings and cache hits included)."""
    return _pipeline(source, params, inline=False)


@functools.lru_cache(maxsize=8)
def _per_video_flow(concurrency: int):
    """:func:`annotate_one` with a task runner of ``concurrency`` threads. Built once per value:
    ``with_options`` costs about 0.2 s (measured in a filter-only re-run's profile), and Prefect
    duplicates the runner for every flow run, so one object serves them all."""
    # the parameters come from a validated AnnotateParameters: validating them again per video
    # is skipped (users calling annotate_one themselves keep the validation)
    return annotate_one.with_options(task_runner=ThreadPoolTaskRunner(max_workers=concurrency),
                                     validate_parameters=False)


@task(name="annotate-video", cache_policy=NO_CACHE)
def annotate_video_task(source: VideoSource, params: AnnotateParameters) -> dict:
    """All stages of one video inside one task (for Dask workers: one video per worker process)."""
    import os

    import cv2
    import torch

    from anthrotap._process import THREADS_ENV

    # a LocalCluster's n workers share this machine's cores; a remote worker uses ANTHROTAP_THREADS or all of its own
    preset = os.environ.get(THREADS_ENV, "")
    threads = int(preset) if params.dask_address and preset.isdigit() and int(preset) > 0 else \
        max(1, (os.cpu_count() or 1) // max(params.workers, 1))
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    os.environ[THREADS_ENV] = str(threads)  # detection, crop re-runs and ray casting
    return _pipeline(source, params, inline=True)


def _pipeline(source: VideoSource, params: AnnotateParameters, inline: bool) -> dict:
    """The stage graph of one video: as Prefect tasks (subflow) or their plain functions (inline)."""
    from tasks.plan import downstream, localized

    source = localized(source)  # a URL input is copied to this machine's scratch folder first
    root, cfg = params.cache_root, params.config
    force = set(params.force) | {d for s in params.force for d in downstream(s)}  # what follows a forced stage
    call = (lambda t: t.fn) if inline else (lambda t: t)
    if not inline:  # Prefect walks every task argument looking for futures; the settings hold none
        cfg = quote(cfg)
    d = call(decode)(root, source, cfg, "decode" in force)
    beside = not inline and params.concurrency > 1
    if beside:
        flows = optical_flow.submit(root, d, cfg, "flow" in force)  # runs beside mesh recovery
    else:
        fl = call(optical_flow)(root, d, cfg, "flow" in force)
    m = call(mesh_recovery)(root, d, cfg, "mesh_recovery" in force)
    p = call(projection)(root, m, cfg, "projection" in force)
    v = call(visibility)(root, m, p, cfg, "visibility" in force)
    if beside:
        fl = flows.result()
    f = call(filtering)(root, p, v, fl, cfg, "filtering" in force)
    if beside:  # metrics beside the export (whose track overlay is most of a filter-only re-run)
        measuring = metrics.submit(root, d, m, p, f, cfg, "metrics" in force)
    else:
        mt = call(metrics)(root, d, m, p, f, cfg, "metrics" in force)
    e = call(export)(root, source, params.output_root, d, m, p, f, cfg, "export" in force)
    if beside:
        mt = measuring.result()
    refs = {r.stage: r for r in (d, m, p, v, fl, f, mt, e)}
    cache = open_cache(root)
    summary = {"name": source.name, **cache.open("metrics", mt.key).attrs,
               "outputs": cache.open("export", e.key).attrs["outputs"],
               "keys": {s: r.key for s, r in refs.items()},
               "seconds": {s: round(r.seconds, 3) for s, r in refs.items()},
               "cache_hit": {s: r.hit for s, r in refs.items()}}
    video_report(summary)
    return summary


@flow(name="annotate", log_prints=True)
def annotate(params: AnnotateParameters = AnnotateParameters()) -> dict:
    """Annotate every input video; returns the dataset summary (also written to the output root)."""
    sources, skipped = _sources(params)
    return _run(sources, skipped, params)


@flow(name="annotate", flow_run_name="annotate {sources[0].name}")
def annotate_sources(sources: list[VideoSource], params: AnnotateParameters) -> dict:
    """The same flow over an explicit list of sources (the CLI calls it once per video)."""
    return _run(sources, [], params)


def effective(params: AnnotateParameters) -> AnnotateParameters:
    """The parameters with their shortcuts applied to the stage settings (``tapvid``)."""
    if params.tapvid and not params.config.export.tapvid_pickle:
        export = params.config.export.model_copy(update={"tapvid_pickle": True})
        params = params.model_copy(update={"config": params.config.model_copy(update={"export": export})})
    return params


def finish_run(rows: list[dict], failures: list[dict], skipped: list[str], seconds: float,
               params: AnnotateParameters) -> dict:
    """The dataset summary of finished videos, written to the output root (``summary.json``,
    ``summary.png``) with the dataset TAP-Vid pickle when asked; returns the summary."""
    params = effective(params)
    from storage.outputs import is_url, join, local_copy, output_dir, publish

    summary = dataset_summary(rows, failures, skipped, seconds)
    shard = f".shard-{params.shard}-of-{params.num_shards}" if params.num_shards > 1 else ""  # shards never clash
    local, remote = output_dir(params.output_root), is_url(params.output_root)
    written = []
    if params.config.export.tapvid_pickle and rows:
        from anthrotap.export import merge_tapvid_pickles

        parts = [local_copy(r["outputs"]["tapvid"]) if remote else r["outputs"]["tapvid"] for r in rows]
        written.append(merge_tapvid_pickles(local / f"tapvid_dataset{shard}.pkl", parts))
        summary["tapvid_dataset"] = join(params.output_root, written[-1].name) if remote else str(written[-1])
    path = write_dataset_summary(local, summary, f"summary{shard}")
    summary["summary_file"] = join(params.output_root, path.name) if remote else str(path)
    if remote:
        publish(params.output_root, local, written + [path, path.with_suffix(".png"), path.with_suffix(".png.key")])
    return summary


def _run(sources: list[VideoSource], skipped: list[str], params: AnnotateParameters) -> dict:
    log = get_run_logger()
    params = effective(params)
    open_cache(params.cache_root).clean_staging(older_than_s=6 * 3600)  # writers of a crashed run
    if skipped:
        log.warning("skipped %d files that are not Let's Dance frames, e.g. %s", len(skipped), skipped[:3])
    log.info("annotating %d videos", len(sources))
    # a progress bar for datasets; one video's progress is its run's state (and the two requests
    # that create and update it are a few per cent of a filter-only re-run)
    progress = create_progress_artifact(progress=0.0, description=f"videos done of {len(sources)}") \
        if len(sources) > 1 else None
    rows, failures = [], []
    start = time.perf_counter()

    def collect(source, outcome: dict):
        if "error" in outcome:  # the failing video is reported; the others go on
            failures.append({"name": source.name, "error": outcome["error"]})
            log.error("video %s failed: %s", source.name, outcome["error"])
        else:
            rows.append(outcome["summary"])

    if params.workers or params.dask_address:
        outcomes = fan_out.with_options(task_runner=_dask_runner(params))(sources, params,
                                                                          str(progress) if progress else None)
        for source, outcome in zip(sources, outcomes):
            collect(source, outcome)
    elif len(sources) == 1:  # its stage tasks in this run: a subflow would add ~8 API requests
        collect(sources[0], _outcome(lambda: _pipeline(sources[0], params, inline=False)))
    else:
        per_video = _per_video_flow(params.concurrency)
        for i, source in enumerate(sources):
            collect(source, _outcome(per_video(source, params, return_state=True).result))
            update_progress_artifact(progress, progress=100.0 * (i + 1) / len(sources))
    for row in rows:
        if not row["trainable"]:
            log.warning("video %s is not trainable: %s", row["name"], row["not_trainable_reason"])
    summary = finish_run(rows, failures, skipped, time.perf_counter() - start, params)
    if rows:
        create_table_artifact(key="annotate-videos", table=[video_row(r) for r in rows],
                              description="one row per video: frames, people, tracks, kept share, complexity, "
                                          "diversity, seconds per stage, cache hits")
    create_markdown_artifact(key="annotate-summary", markdown=summary_markdown(summary, params),
                             description="dataset summary")
    return summary


def _dask_runner(params: AnnotateParameters):
    from prefect_dask import DaskTaskRunner

    if params.dask_address:  # an existing cluster: its workers may be other machines
        return DaskTaskRunner(address=params.dask_address)
    return DaskTaskRunner(cluster_kwargs={"n_workers": params.workers, "threads_per_worker": 1, "processes": True,
                                          "dashboard_address": None, "host": "127.0.0.1"})


def _outcome(summary) -> dict:
    """One video's ``summary()`` (a finished run's ``state.result``, or its stages run in this
    flow) -> {"summary": ...}, or {"error": "Type: message"} if it raises: the video fails, not
    the run."""
    try:
        return {"summary": summary()}
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


@flow(name="annotate-fan-out", flow_run_name="Dask workers")
def fan_out(sources: list[VideoSource], params: AnnotateParameters, progress_id: str | None) -> list[dict]:
    """Videos as tasks on Dask worker processes (LocalCluster); progress (the artifact
    ``progress_id``, if any) updated as they finish."""
    from uuid import UUID

    futures = [annotate_video_task.submit(source, params) for source in sources]
    outcomes = []
    for i, future in enumerate(futures):
        future.wait()
        outcomes.append(_outcome(future.state.result))
        if progress_id is not None:
            update_progress_artifact(UUID(progress_id), progress=100.0 * (i + 1) / len(sources))
    return outcomes


def summary_markdown(summary: dict, params: AnnotateParameters) -> str:
    import base64

    from storage.outputs import display, output_dir

    from .report import summary_figure_png

    lines = [f"# AnthroTAP run: {summary['videos_done']} videos done, {len(summary['failed'])} failed",
             f"- complexity {summary['complexity']:.4f}, diversity {summary['diversity']:.4f}",
             f"- tracks kept {summary['tracks_kept']} of {summary['tracks']}; exported {summary['tracks_exported']} "
             f"with {summary['labelled_points']} labelled points",
             f"- outputs: `{display(params.output_root)}` (summary `{summary.get('summary_file', '')}`)",
             f"- cache: `{display(params.cache_root)}`, stage hits {summary['cache_hits']} of {summary['stage_runs']}"]
    for f in summary["failed"]:
        lines.append(f"- **failed** `{f['name']}`: {f['error']}")
    for v in summary["not_trainable"]:
        lines.append(f"- **not trainable** `{v['name']}`: {v['reason']}")
    if summary["videos"]:
        written = output_dir(params.output_root) / Path(summary["summary_file"]).with_suffix(".png").name \
            if summary.get("summary_file") else None
        drawn = written.read_bytes() if written is not None and written.is_file() else summary_figure_png(summary)
        png = base64.b64encode(drawn).decode()  # drawn once, by finish_run
        lines += ["", f"![dataset summary](data:image/png;base64,{png})"]
    return "\n".join(lines)


if __name__ == "__main__":
    annotate()
