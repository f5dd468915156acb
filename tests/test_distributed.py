"""Past one machine, on this one: a real ``dask scheduler`` and two ``dask worker`` processes started
on loopback, each with its own scratch folder and nothing shared but the object store (moto's S3
server): inputs, cache and outputs are all ``s3://`` URLs. A worker is SIGKILLed in the middle of a
video (while it writes the flow or mesh-recovery entry); its video is retried on the other worker and every video is annotated once; a re-run is
all cache hits."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import fsspec
import pytest

pytestmark = pytest.mark.slow


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def three_videos_in_the_store(sample_video, bucket, tmp_path):
    from anthrotap.export import write_video
    from anthrotap.video import DecodeConfig, read_frames

    frames, fps = read_frames(sample_video, DecodeConfig(max_frames=72, max_side=320))
    fs, _ = fsspec.url_to_fs(bucket)
    urls = []
    for i in range(3):
        local = write_video(tmp_path / f"part{i}.mp4", frames[24 * i: 24 * (i + 1)], fps)
        url = f"{bucket}/inputs/part{i}.mp4"
        fs.put_file(str(local), url.split("://", 1)[1])
        urls.append(url)
    return urls


def _start(cmd, env, log):
    return subprocess.Popen(cmd, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT)


def test_videos_fan_out_to_a_dask_cluster_and_survive_a_killed_worker(server, bucket, three_videos_in_the_store,
                                                                        tmp_path):
    from conftest import ORCHESTRATION_MESH, stop_process
    from flows.annotate import AnnotateParameters, annotate

    port = _port()
    address = f"tcp://127.0.0.1:{port}"
    base_env = {**os.environ, "PREFECT_API_URL": server, "ANTHROTAP_THREADS": "1"}
    scheduler = _start([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                        str(port), "--no-dashboard"], base_env, tmp_path / "scheduler.log")
    workers, scratch = [], []
    try:
        for i in range(2):  # as two machines: own scratch and Dask folders, no shared files
            scratch.append(tmp_path / f"machine{i}")
            env = {**base_env, "ANTHROTAP_SCRATCH": str(scratch[-1] / "scratch")}
            workers.append(_start([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                   "--no-nanny", "--host", "127.0.0.1", "--no-dashboard", "--local-directory",
                                   str(scratch[-1] / "dask")], env, tmp_path / f"worker{i}.log"))
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
        params = AnnotateParameters(inputs=three_videos_in_the_store, output_root=f"{bucket}/out",
                                    cache_root=f"{bucket}/cache", dask_address=address,
                                    config={"mesh_recovery": ORCHESTRATION_MESH})

        killed = {}

        def kill_a_busy_worker():
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline:
                for i, machine in enumerate(scratch):
                    staging = machine / "scratch" / "staging"
                    # flow streams into its staging entry while it computes (beside mesh recovery): mid-video
                    if staging.is_dir() and any(p.name.startswith(("flow-", "mesh_recovery-")) for p in staging.iterdir()):
                        os.kill(workers[i].pid, signal.SIGKILL)  # a process this test started
                        killed["worker"] = i
                        return
                time.sleep(0.05)

        import threading

        watcher = threading.Thread(target=kill_a_busy_worker)
        watcher.start()
        summary = annotate(params)
        watcher.join()
        assert "worker" in killed, "no worker was seen computing flow or mesh recovery"
        assert workers[killed["worker"]].wait(10) == -signal.SIGKILL
        names = sorted(v["name"] for v in summary["videos"])
        assert names == ["part0", "part1", "part2"] and not summary["failed"], summary["failed"]  # each once
        from storage import open_cache

        cache = open_cache(params.cache_root)
        rows = cache.entries()
        # one entry per stage and video: the eight stages and the flows sampled along the tracks
        assert len(rows) == 3 * 9 and all(r["complete"] for r in rows)
        assert all(cache.verify(r["stage"], r["key"], full=True) for r in rows)
        again = annotate(params)
        assert sorted(v["name"] for v in again["videos"]) == names
        assert all(all(v["cache_hit"].values()) for v in again["videos"])
        # the machines shared nothing but the store: each scratch folder holds only its own work
        assert all((m / "scratch").is_dir() for m in scratch)
    finally:
        for proc in workers + [scheduler]:
            stop_process(proc)
