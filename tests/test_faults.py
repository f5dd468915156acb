"""Faults a long dataset run must survive (real processes, the real Prefect server, Zarr on disk).

A CLI run is SIGKILLed while it writes each stage in turn (``ANTHROTAP_FAILPOINT`` makes the
process kill itself at that exact point); two runs share one cache at once; the cache root is a
tiny tmpfs that fills up. Each time: nothing partial is committed, every committed entry
verifies, and a re-run computes only what is missing.
"""

import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from anthrotap.export import load_training_npy
from storage import StageCache
from storage.cache import FAILPOINT_ENV

pytestmark = pytest.mark.slow

# the cache entries of one video: the eight stages and the flows sampled along the tracks (inside filtering)
STAGES = ("decode", "mesh_recovery", "projection", "visibility", "flow", "flow_samples", "filtering", "metrics", "export")


def _params(clip, tmp_path, cache_root=None):
    from flows.annotate import AnnotateParameters

    from conftest import ORCHESTRATION_MESH

    return AnnotateParameters(inputs=[str(clip)], output_root=str(tmp_path / "out"),
                              cache_root=str(cache_root or tmp_path / "cache"),
                              config={"mesh_recovery": ORCHESTRATION_MESH})


def _cli(params, server, extra_env=None, wait=True):
    env = {**os.environ, "PREFECT_API_URL": server, **(extra_env or {})}
    config = Path(params.output_root).parent / "annotate_config.json"
    config.parent.mkdir(parents=True, exist_ok=True)
    config.write_text(params.config.model_dump_json())  # the same settings as the in-process runs
    cmd = [sys.executable, "-m", "anthrotap.cli", "annotate", *params.inputs, "--out", params.output_root,
           "--cache", params.cache_root, "--config", str(config)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if wait:
        proc.out, proc.err = proc.communicate(timeout=300)
    return proc


def _committed(cache: StageCache) -> dict:
    rows = {r["stage"]: r for r in cache.entries()}
    assert all(r["complete"] and cache.verify(r["stage"], r["key"], full=True) for r in rows.values())
    return rows


def _labels_are_sound(params):
    from pathlib import Path

    labels = list((Path(params.output_root) / "labels").glob("*.npy"))
    assert labels
    for path in labels:
        record = load_training_npy(path)
        assert np.isfinite(record["tracks"]).all()


@pytest.mark.parametrize("stage, point", [(s, "written") for s in STAGES] + [("flow", "marked")])
def test_run_killed_while_writing_each_stage_resumes(server, clip, tmp_path, stage, point):
    from flows.annotate import annotate

    params = _params(clip, tmp_path)
    killed = _cli(params, server, {FAILPOINT_ENV: f"{stage}:{point}"})
    assert killed.returncode == -9, killed.err[-2000:]
    cache = StageCache(params.cache_root)
    before = _committed(cache)  # what was committed before the kill is intact
    assert stage not in before
    assert any(p.name.startswith(f"{stage}-") for p in cache.staging_dir.iterdir())  # its half-done write
    resumed = annotate(params)
    hits = resumed["videos"][0]["cache_hit"]
    # only the unfinished stages ran (the summary reports the eight stages; flow_samples is inside filtering)
    assert {s for s, hit in hits.items() if hit} == set(before) - {"flow_samples"}
    after = _committed(cache)
    assert set(after) == set(STAGES) and all(after[s]["key"] == before[s]["key"] for s in before)
    assert not any(cache.staging_dir.iterdir())  # the killed writer's staging was removed
    _labels_are_sound(params)


def test_two_runs_at_once_on_the_same_videos_and_cache(server, clip, tmp_path):
    from flows.annotate import annotate

    params = _params(clip, tmp_path)
    runs = [_cli(params, server, wait=False) for _ in range(2)]
    for run in runs:
        run.out, run.err = run.communicate(timeout=300)
        assert run.returncode == 0, run.err[-2000:]
    cache = StageCache(params.cache_root)
    entries = _committed(cache)
    assert sorted(entries) == sorted(STAGES) and len(cache.entries()) == len(STAGES)  # one entry per key
    assert not any(cache.staging_dir.iterdir())
    _labels_are_sound(params)
    assert not list((tmp_path / "out").rglob("*.partial-*"))  # no writer's temporary left behind
    again = annotate(params)
    assert all(again["videos"][0]["cache_hit"].values())


@pytest.fixture
def small_fs(tmp_path, clip):
    """A tmpfs (root only) with room for the clip's decoded frames (measured first) plus 600 kB,
    not for every stage."""
    from anthrotap.annotate import AnnotateConfig
    from anthrotap.sources import VideoSource
    from tasks.stages import decode

    probe = tmp_path / "probe"
    ref = decode.fn(str(probe), VideoSource(name="clip", path=str(clip)), AnnotateConfig())
    decoded = sum(f.stat().st_size for f in StageCache(probe).path("decode", ref.key).rglob("*") if f.is_file())
    mount = tmp_path / "tmpfs"
    mount.mkdir()
    size_kb = decoded // 1024 + 600
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def test_a_full_cache_disk_fails_clearly_keeps_earlier_entries_and_resumes(server, clip, tmp_path, small_fs):
    from flows.annotate import annotate

    params = _params(clip, tmp_path, cache_root=small_fs / "cache")
    full = annotate(params)
    assert full["videos"] == [] and len(full["failed"]) == 1
    error = full["failed"][0]["error"]
    assert "no space left" in error.lower() and str(small_fs) in error, error
    cache = StageCache(params.cache_root)
    before = _committed(cache)
    assert before and set(before) != set(STAGES)
    assert not any(cache.staging_dir.iterdir())  # the failed write left nothing behind
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_fs)], check=True)  # space freed
    resumed = annotate(params)
    hits = resumed["videos"][0]["cache_hit"]
    assert {s for s, hit in hits.items() if hit} == set(before) - {"flow_samples"}
    assert set(_committed(cache)) == set(STAGES)
    _labels_are_sound(params)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_prefect_server_restart_during_a_run(clip, tmp_path):
    """A real server (its own SQLite) is stopped mid-run and started again: the run goes on (the
    client retries), its flow runs end Completed on the restarted server, and a re-run is all
    cache hits."""
    import signal
    import time
    import urllib.request

    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"), "PREFECT_API_URL": api,
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}
    prefect = os.path.join(os.path.dirname(sys.executable), "prefect")
    log = open(tmp_path / "server.log", "a")

    def start_server():
        proc = subprocess.Popen([prefect, "server", "start", "--host", "127.0.0.1", "--port", str(port)], env=env,
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        for _ in range(240):
            try:
                urllib.request.urlopen(api + "/health", timeout=2)
                return proc
            except OSError:
                time.sleep(0.5)
        raise AssertionError(f"Prefect server did not start: {(tmp_path / 'server.log').read_text()[-2000:]}")

    def stop_server(proc):
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)

    server = start_server()
    try:
        params = _params(clip, tmp_path)
        run = _cli(params, api, {"PREFECT_HOME": env["PREFECT_HOME"]}, wait=False)
        decoded = tmp_path / "cache" / "entries" / "decode"
        deadline = time.time() + 180
        while time.time() < deadline and not (decoded.is_dir() and any(decoded.iterdir())):
            time.sleep(0.05)
        stop_server(server)  # mid-run: mesh recovery and flow are running
        time.sleep(3)
        server = start_server()
        run.out, run.err = run.communicate(timeout=300)
        assert run.returncode == 0, run.err[-2000:]
        cache = StageCache(params.cache_root)
        assert set(_committed(cache)) == set(STAGES)
        from prefect.client.orchestration import get_client
        from prefect.settings import PREFECT_API_URL, temporary_settings

        with temporary_settings({PREFECT_API_URL: api}), get_client(sync_client=True) as client:
            states = {r.name: r.state.type.value for r in client.read_flow_runs()}
        assert states and set(states.values()) == {"COMPLETED"}, states
        again = _cli(params, api, {"PREFECT_HOME": env["PREFECT_HOME"]})
        assert again.returncode == 0 and "8/8 stages cached" in again.out, again.out + again.err[-1000:]
    finally:
        stop_server(server)
        log.close()
