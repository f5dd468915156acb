"""The annotate flow on a real Prefect server with the Zarr cache on disk (tiny real clip).

First run computes every stage; the second is all cache hits; a new tau_dist recomputes only
filtering and what follows; a tampered entry is detected and recomputed; a run killed with
SIGKILL resumes; a batch with a corrupt video completes the others and reports the bad one.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from anthrotap.annotate import AnnotateConfig
from anthrotap.export import load_training_npy
from anthrotap.filtering import FilterParams
from storage import StageCache

pytestmark = pytest.mark.slow

UPSTREAM = ("decode", "mesh_recovery", "projection", "visibility", "flow")
DOWNSTREAM = ("filtering", "metrics", "export")


def _params(clip, tmp_path, **config):
    from flows.annotate import AnnotateParameters

    from conftest import ORCHESTRATION_MESH

    return AnnotateParameters(inputs=[str(clip)], output_root=str(tmp_path / "out"), cache_root=str(tmp_path / "cache"),
                              config=AnnotateConfig(**{"mesh_recovery": ORCHESTRATION_MESH, **config}))


def _hits(summary):
    return summary["videos"][0]["cache_hit"]


def _subflows(flow_run_id) -> list:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterParentFlowRunId

    with get_client(sync_client=True) as client:
        return client.read_flow_runs(flow_run_filter=FlowRunFilter(
            parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=[flow_run_id])))


def _artifacts(flow_run_id) -> list:
    """The artifacts of a flow run and of its subflow runs, oldest first."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId
    from prefect.client.schemas.sorting import ArtifactSort

    runs = [flow_run_id] + [r.id for r in _subflows(flow_run_id)]
    with get_client(sync_client=True) as client:
        return client.read_artifacts(artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=runs)),
                                     sort=ArtifactSort.CREATED_DESC)[::-1]


def test_cold_then_cached_then_filter_only(server, clip, tmp_path):
    from flows.annotate import annotate

    params = _params(clip, tmp_path)
    state = annotate(params, return_state=True)
    cold = state.result()
    assert cold["failed"] == [] and not any(_hits(cold).values())
    # one video: the run's state is its progress (no progress artifact to create and update, two
    # API requests of every re-run); the video's report, the table and the summary are there
    kinds = sorted((a.type, a.key or "") for a in _artifacts(state.state_details.flow_run_id))
    assert kinds == [("markdown", "annotate-summary"), ("markdown", "video-clip"), ("table", "annotate-videos")], kinds
    assert _subflows(state.state_details.flow_run_id) == []  # the stage tasks are the run's own
    labels = load_training_npy(cold["videos"][0]["outputs"]["labels"])
    assert labels["tracks"].shape[0] == 100 and np.isfinite(labels["tracks"]).all()
    from test_outputs import assert_labels_match_entries

    assert_labels_match_entries(cold["videos"][0], params.cache_root, params.config)
    png = tmp_path / "out" / "summary.png"
    drawn = png.stat().st_mtime_ns
    warm = annotate(params)
    assert all(_hits(warm).values())
    assert warm["videos"][0]["tracks_kept"] == cold["videos"][0]["tracks_kept"]
    # the UI marks every task run of the cached run as a hit (the server records task runs from
    # the engine's events, so give it a moment)
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.sorting import TaskRunSort

    for _ in range(40):
        with get_client(sync_client=True) as client:
            names = [r.name for r in client.read_task_runs(sort=TaskRunSort.EXPECTED_START_TIME_DESC, limit=8)]
        if all(n.endswith("· cache hit") for n in names):
            break
        time.sleep(0.5)
    assert sorted(n.split(" · ")[0] for n in names) == sorted(UPSTREAM + DOWNSTREAM), names
    assert all(n.endswith("· cache hit") for n in names), names
    assert png.stat().st_mtime_ns == drawn  # what the figure shows did not change: not drawn again
    cache = StageCache(params.cache_root)
    samples = [cache.entries_dir / "flow_samples" / f"{r['key']}.zarr" for r in cache.entries()
               if r["stage"] == "flow_samples"]
    assert len(samples) == 1
    inode = samples[0].stat().st_ino
    retuned = annotate(params.model_copy(update={"config": params.config.model_copy(
        update={"filtering": FilterParams(tau_dist=2.5)})}))
    hits = _hits(retuned)
    assert all(hits[s] for s in UPSTREAM) and not any(hits[s] for s in DOWNSTREAM)
    # the flows sampled along the tracks do not depend on the filter: the new filter read the
    # entry the cold run wrote (not recomputed, not replaced) instead of the dense flows
    assert [r["key"] for r in cache.entries() if r["stage"] == "flow_samples"] == [samples[0].name[:-5]]
    assert samples[0].stat().st_ino == inode
    assert png.stat().st_mtime_ns != drawn  # other labels: the figure is drawn again
    cache = StageCache(params.cache_root)
    assert all(cache.verify(r["stage"], r["key"]) for r in cache.entries())


def test_tampered_entry_is_recomputed(server, clip, tmp_path):
    from flows.annotate import annotate

    params = _params(clip, tmp_path)
    annotate(params)
    cache = StageCache(params.cache_root)
    (mesh,) = [r for r in cache.entries() if r["stage"] == "mesh_recovery"]
    chunk = next(f for f in (cache.path("mesh_recovery", mesh["key"]) / "param_transl").rglob("*")
                 if f.is_file() and f.name != "zarr.json")
    chunk.write_bytes(b"garbage")
    cli = [sys.executable, "-m", "anthrotap.cli", "cache"]
    verify = subprocess.run(cli + ["verify", "--cache", params.cache_root], capture_output=True, text=True)
    assert verify.returncode == 1 and f"mesh_recovery/{mesh['key']}" in verify.stderr
    again = annotate(params)
    hits = _hits(again)
    assert hits["decode"] and hits["flow"] and not hits["mesh_recovery"]
    assert cache.verify("mesh_recovery", mesh["key"])  # the same key, committed again
    assert subprocess.run(cli + ["verify", "--cache", params.cache_root]).returncode == 0
    # gc keeps exactly what the current config references for this input
    cache.put("filtering", "0" * 64, {"x": np.zeros(2)})  # an entry of an older configuration
    config = tmp_path / "config.json"
    config.write_text(params.config.model_dump_json())
    gc = subprocess.run(cli + ["gc", str(clip), "--out", params.output_root, "--config", str(config), "--cache",
                               params.cache_root], capture_output=True, text=True)
    assert gc.returncode == 0, gc.stderr
    left = [(r["stage"], r["key"]) for r in cache.entries()]
    assert len(left) == 9 and ("filtering", "0" * 64) not in left  # 8 stages and the flows sampled along the tracks


def test_batch_with_a_corrupt_video_completes_the_others(server, clip, tmp_path):
    from flows.annotate import annotate

    broken = tmp_path / "broken.mp4"
    broken.write_bytes(clip.read_bytes()[:2000])  # truncated mp4
    params = _params(clip, tmp_path).model_copy(update={"inputs": [str(broken), str(clip)]})
    state = annotate(params, return_state=True)
    summary = state.result()
    assert [v["name"] for v in summary["videos"]] == ["clip"]
    assert [f["name"] for f in summary["failed"]] == ["broken"]
    assert "broken.mp4" in summary["failed"][0]["error"]
    # what the UI shows: progress over both videos, the good one's report, the table, the summary
    # naming the failure
    arts = {(a.type, a.key): a for a in _artifacts(state.state_details.flow_run_id)}
    assert arts[("progress", None)].data == 100.0
    report = arts[("markdown", "video-clip")].data
    assert report.startswith("## clip") and "data:image/jpeg;base64,/9j/" in report and "labels: [clip.npy]" in report
    table = arts[("table", "annotate-videos")].data
    assert "clip" in str(table) and "broken" not in str(table)
    assert "**failed** `broken`" in arts[("markdown", "annotate-summary")].data


def test_a_single_video_runs_its_stages_in_the_run_itself(server, clip, tmp_path):
    """One input: no per-video subflow (its stage tasks belong to the run); a failing stage still
    fails only the video, which the summary names with its file, and the run completes."""
    from flows.annotate import annotate

    broken = tmp_path / "broken.mp4"
    broken.write_bytes(clip.read_bytes()[:2000])  # truncated mp4: decode fails
    state = annotate(_params(broken, tmp_path), return_state=True)
    assert state.is_completed()
    summary = state.result()
    assert summary["videos"] == [] and [f["name"] for f in summary["failed"]] == ["broken"]
    assert "broken.mp4" in summary["failed"][0]["error"]
    assert _subflows(state.state_details.flow_run_id) == []
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    for _ in range(40):  # the server records task runs from the engine's events
        with get_client(sync_client=True) as client:
            runs = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(
                any_=[state.state_details.flow_run_id])))
        if runs and all(r.state is not None and r.state.is_final() for r in runs):
            break
        time.sleep(0.5)
    assert [(r.name.split("-")[0], r.state.type.value) for r in runs] == [("decode", "FAILED")], runs


def test_killed_run_resumes_from_the_cache(server, clip, tmp_path):
    from flows.annotate import annotate

    params = _params(clip, tmp_path)
    env = {**os.environ, "PREFECT_API_URL": server}
    proc = subprocess.Popen([sys.executable, "-m", "anthrotap.cli", "annotate", str(clip), "--out", params.output_root,
                             "--cache", params.cache_root], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    cache_dir = tmp_path / "cache" / "entries" / "decode"
    deadline = time.time() + 120
    while time.time() < deadline and not (cache_dir.is_dir() and any(cache_dir.iterdir())):
        time.sleep(0.05)
    time.sleep(0.5)  # mid-way: mesh recovery / flow are running
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    cache = StageCache(params.cache_root)
    done_before = {r["stage"] for r in cache.entries()}
    assert "decode" in done_before and "export" not in done_before
    resumed = annotate(params)
    hits = _hits(resumed)
    assert hits["decode"] and not hits["export"]
    assert {s for s, h in hits.items() if h} == done_before  # only the unfinished stages ran
    assert all(cache.verify(r["stage"], r["key"]) for r in cache.entries())
    assert not any(cache.staging_dir.iterdir())  # the killed writer's staging was cleaned at start


def test_dask_workers_fan_out_videos_and_share_the_cache(server, clip, tmp_path):
    from flows.annotate import annotate

    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video")
    params = _params(clip, tmp_path).model_copy(update={"inputs": [str(clip), str(broken)], "workers": 2})
    fanned = annotate(params)
    assert [v["name"] for v in fanned["videos"]] == ["clip"] and [f["name"] for f in fanned["failed"]] == ["broken"]
    assert "broken.mp4" in fanned["failed"][0]["error"]
    assert not any(_hits(fanned).values())
    sequential = annotate(params.model_copy(update={"inputs": [str(clip)], "workers": 0}))
    assert all(_hits(sequential).values())  # same keys whichever way the videos ran
