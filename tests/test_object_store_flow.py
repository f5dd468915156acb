"""The annotate flow with its cache and outputs on a real S3-compatible server (moto, its own
process on loopback): cold, warm and filter-only runs; two runs at once on one key; a writer
SIGKILLed mid-upload; the store restarted mid-run. Each time nothing partial is committed and
every committed entry verifies in full."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import fsspec
import numpy as np
import pytest

from anthrotap.export import load_training_npy
from storage import open_cache
from storage.cache import FAILPOINT_ENV

pytestmark = pytest.mark.slow

# the cache entries of one video: the eight stages and the flows sampled along the tracks (inside filtering)
STAGES = ("decode", "mesh_recovery", "projection", "visibility", "flow", "flow_samples", "filtering", "metrics", "export")


def _params(video, bucket, **extra):
    from flows.annotate import AnnotateParameters

    from conftest import ORCHESTRATION_MESH

    config = extra.pop("config", {"mesh_recovery": ORCHESTRATION_MESH})
    return AnnotateParameters(inputs=[str(video)], output_root=f"{bucket}/out", cache_root=f"{bucket}/cache",
                              config=config, **extra)


def _committed(cache) -> dict:
    """The committed entries (each verified in full); a folder without a marker is not one."""
    rows = {r["stage"]: r for r in cache.entries() if r["complete"]}
    assert all(cache.verify(r["stage"], r["key"], full=True) for r in rows.values()), rows
    return rows


def _cli(params, server, extra_env=None, wait=True, tmp=None):
    env = {**os.environ, "PREFECT_API_URL": server, **(extra_env or {})}
    config = Path(tmp) / f"config-{time.monotonic_ns()}.json"
    config.write_text(params.config.model_dump_json())
    cmd = [sys.executable, "-m", "anthrotap.cli", "annotate", *params.inputs, "--out", params.output_root,
           "--cache", params.cache_root, "--config", str(config)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if wait:
        proc.out, proc.err = proc.communicate(timeout=300)
    return proc


def test_cold_warm_and_filter_only_runs_on_the_store(server, clip, bucket, tmp_path):
    from flows.annotate import annotate

    video = f"{bucket}/inputs/clip.mp4"  # the input itself comes from the store too
    fs, _ = fsspec.url_to_fs(bucket)
    fs.put_file(str(clip), video.split("://", 1)[1])
    params = _params(video, bucket)
    cold = annotate(params)
    assert cold["videos_done"] == 1 and not cold["failed"], cold["failed"]
    row = cold["videos"][0]
    assert not any(row["cache_hit"].values())
    cache = open_cache(params.cache_root)
    assert sorted(_committed(cache)) == sorted(STAGES)
    labels = row["outputs"]["labels"]
    assert labels.startswith(f"{bucket}/out/labels/")
    local = tmp_path / "labels.npy"
    fs.get_file(labels.split("://", 1)[1], str(local))
    record = load_training_npy(local)
    assert np.isfinite(record["tracks"]).all() and record["tracks"].size > 1000
    first = local.read_bytes()
    assert fs.exists(f"{bucket}/out/summary.json".split("://", 1)[1])

    # the credentials (from the environment) appear in no summary, marker, entry or log line
    secrets = [os.environ["AWS_SECRET_ACCESS_KEY"], os.environ["AWS_ACCESS_KEY_ID"]]
    stored = [fs.cat_file(p) for p in fs.find(bucket.split("://", 1)[1])
              if p.endswith((".json", ".key")) or "/out/summary" in p]
    assert stored and not any(s.encode() in blob for s in secrets for blob in stored)
    assert not any(s in json.dumps(cold, default=str) for s in secrets)
    assert not any(s in line for s in secrets for line in _run_logs())

    warm = annotate(params)
    assert all(warm["videos"][0]["cache_hit"].values())

    # filter-only: a new tau_dist recomputes filtering and what follows, nothing before it
    video_out = row["outputs"]["video"].split("://", 1)[1]
    uploaded = fs.info(video_out)["LastModified"]
    settings = params.config.model_dump()
    settings["filtering"]["tau_dist"] *= 1.5
    refiltered = annotate(params.model_copy(update={"config": type(params.config)(**settings)}))
    hits = refiltered["videos"][0]["cache_hit"]
    assert {s for s, h in hits.items() if not h} == {"filtering", "metrics", "export"}
    assert refiltered["videos"][0]["outputs"]["labels"] == labels
    fs.get_file(labels.split("://", 1)[1], str(local))
    assert local.read_bytes() != first  # the new labels were uploaded in place of the old
    fs.invalidate_cache()
    assert fs.info(video_out)["LastModified"] == uploaded  # the unchanged video was not uploaded again

    # the first setting again: all hits, but its label file was overwritten: export runs again
    back = annotate(params)
    hits = back["videos"][0]["cache_hit"]
    assert {s for s, h in hits.items() if not h} == {"export"}
    fs.get_file(labels.split("://", 1)[1], str(local))
    assert local.read_bytes() == first


def _run_logs() -> list[str]:
    import anyio
    from prefect.client.orchestration import get_client

    async def read():
        async with get_client() as client:
            return [log.message for log in await client.read_logs(limit=200)]

    return anyio.run(read)


def test_two_runs_at_once_on_one_key(server, short_clip, bucket, tmp_path):
    video = f"{bucket}/inputs/short.mp4"  # the CLI takes the input as a URL too
    fs, _ = fsspec.url_to_fs(bucket)
    fs.put_file(str(short_clip), video.split("://", 1)[1])
    params = _params(video, bucket)
    runs = [_cli(params, server, wait=False, tmp=tmp_path) for _ in range(2)]
    for run in runs:
        run.out, run.err = run.communicate(timeout=300)
        assert run.returncode == 0, run.err[-2000:]
    cache = open_cache(params.cache_root)
    entries = _committed(cache)
    assert sorted(entries) == sorted(STAGES) and len(cache.entries()) == len(STAGES)
    assert all("short: " in run.out for run in runs)  # each run reports the video by its name
    for stage, row in entries.items():  # exactly one data folder per entry: the loser removed its own
        folders = [p for p in fs.ls(f"{cache.base}/entries/{stage}/{row['key']}") if p.endswith(".zarr")]
        assert len(folders) == 1, (stage, folders)


def test_writer_killed_mid_upload_commits_nothing_partial_and_the_rerun_completes(server, short_clip, bucket,
                                                                                    tmp_path):
    from flows.annotate import annotate

    params = _params(short_clip, bucket)
    killed = _cli(params, server, {FAILPOINT_ENV: "flow:uploading"}, tmp=tmp_path)
    assert killed.returncode == -9, killed.err[-2000:]
    cache = open_cache(params.cache_root)
    before = _committed(cache)
    assert "flow" not in before and "decode" in before
    fs, _ = fsspec.url_to_fs(bucket)
    partial = [p for p in fs.find(f"{cache.base}/entries/flow") if "/data-" in p]
    assert partial and not any(p.endswith("marker.json") for p in fs.find(f"{cache.base}/entries/flow"))
    resumed = annotate(params)
    hits = resumed["videos"][0]["cache_hit"]
    assert {s for s, hit in hits.items() if hit} == set(before)
    after = _committed(cache)
    assert set(after) == set(STAGES)
    # the killed writer's half-uploaded folder and intent were removed at the start of the re-run
    flow_dir = f"{cache.base}/entries/flow/{after['flow']['key']}"
    assert len([p for p in fs.ls(flow_dir) if p.endswith(".zarr")]) == 1
    assert not fs.exists(f"{cache.base}/staging") or not fs.ls(f"{cache.base}/staging")


def test_store_restarted_mid_run(server, short_clip, tmp_path):
    """moto keeps its state in memory, so the restarted store is empty: the run must fail clearly
    or finish, never commit an entry computed from data that vanished, and a re-run completes."""
    import socket

    from conftest import S3_ENV, start_s3_server, stop_process

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    store, url = start_s3_server(port)
    env = {**S3_ENV, "AWS_ENDPOINT_URL": url, "ANTHROTAP_SCRATCH": str(tmp_path / "scratch"),
           "ANTHROTAP_STORE_RETRY_S": "20"}
    fs = fsspec.filesystem("s3", endpoint_url=url, key=S3_ENV["AWS_ACCESS_KEY_ID"], secret=S3_ENV["AWS_SECRET_ACCESS_KEY"],
                           skip_instance_cache=True)
    fs.mkdir("restart")
    params = _params(short_clip, "s3://restart")
    run = _cli(params, server, env, wait=False, tmp=tmp_path)
    try:
        deadline = time.monotonic() + 120
        while not fs.exists("restart/cache/entries/decode") and time.monotonic() < deadline:
            time.sleep(0.2)  # decode committed: mesh recovery reads frames from the store now
        assert run.poll() is None, run.communicate()[1][-2000:]
        stop_process(store)
        time.sleep(2)
        store, _ = start_s3_server(port)
        fs.invalidate_cache()
        fs.mkdir("restart")
        run.out, run.err = run.communicate(timeout=300)
        text = run.out + run.err
        failed = [line for line in text.splitlines() if line.startswith("FAILED")]
        if run.returncode != 0 or failed:  # a clear error: it names the store and what it lost
            assert failed and all("s3://restart" in line for line in failed), text[-3000:]
        cache = open_cache_at(params.cache_root, env)
        committed = {r["stage"]: r for r in cache.entries() if r["complete"]}  # a marker naming its data
        assert all(cache.verify(s, r["key"], full=True) for s, r in committed.items())
        # nothing downstream of the lost decode entry was committed from fill values
        assert "mesh_recovery" not in committed or "decode" in committed, \
            f"committed after the restart: {sorted(committed)}; rc {run.returncode}; run's output:\n{text[-4000:]}"
        again = _cli(params, server, env, tmp=tmp_path)
        assert again.returncode == 0 and "FAILED" not in again.err, again.err[-2000:]
        cache = open_cache_at(params.cache_root, env)
        assert sorted(r["stage"] for r in cache.entries()) == sorted(STAGES)
        assert all(cache.verify(r["stage"], r["key"], full=True) for r in cache.entries())
    finally:
        if run.poll() is None:
            run.kill()
        stop_process(store)


def open_cache_at(root, env):
    """A cache handle that talks to the server named in ``env`` (not this process's default)."""
    from storage import ObjectStageCache

    return ObjectStageCache(root, {"endpoint_url": env["AWS_ENDPOINT_URL"], "key": env["AWS_ACCESS_KEY_ID"],
                                   "secret": env["AWS_SECRET_ACCESS_KEY"], "skip_instance_cache": True})
