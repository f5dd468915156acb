"""The recipe for N machines with Prefect: the letsdance deployment, two process workers of one
work pool (separate processes with their own scratch folders), one flow run per shard of a
Let's Dance root, the cache and outputs on a shared object store (moto's S3 server on loopback).
Every clip is annotated by exactly one shard, each worker runs one of the flow runs, and the
shards' summaries do not overwrite each other."""

import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import fsspec
import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def letsdance_root(sample_video, tmp_path):
    """A Let's Dance root of four 24-frame clips (rgb/<category>/<clip>_<NNNN>.jpg), two per shard."""
    import cv2

    from anthrotap.video import DecodeConfig, read_frames
    from flows.annotate import shard_of

    frames, _ = read_frames(sample_video, DecodeConfig(max_frames=96, max_side=256))
    names = [n for n in (f"clip{i}" for i in range(40))]
    chosen = [n for n in names if shard_of(f"dance/{n}", 2) == 0][:2] + [n for n in names if shard_of(f"dance/{n}", 2) == 1][:2]
    folder = tmp_path / "letsdance" / "rgb" / "dance"
    folder.mkdir(parents=True)
    for c, name in enumerate(chosen):
        for t in range(24):
            cv2.imwrite(str(folder / f"{name}_{t + 1:04d}.jpg"), cv2.cvtColor(frames[24 * c + t], cv2.COLOR_RGB2BGR))
    return tmp_path / "letsdance", sorted(f"dance/{n}" for n in chosen)


def test_two_prefect_workers_annotate_one_shard_each(server, bucket, letsdance_root, tmp_path):
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment

    from conftest import ORCHESTRATION_MESH, stop_process

    root, clips = letsdance_root
    pool = f"anthrotap-test-{uuid.uuid4().hex[:8]}"
    env = {**os.environ, "PREFECT_API_URL": server, "ANTHROTAP_HOME": str(ROOT), "PREFECT_WORKER_QUERY_SECONDS": "2"}
    prefect = [sys.executable, "-m", "prefect"]
    subprocess.run([*prefect, "--no-prompt", "work-pool", "create", pool, "--type", "process"], env=env, check=True,
                   capture_output=True, timeout=120)
    deployed = subprocess.run([*prefect, "--no-prompt", "deploy", "--name", "letsdance", "--pool", pool], cwd=ROOT,
                              env=env, capture_output=True, text=True, timeout=300)
    assert deployed.returncode == 0, deployed.stdout[-2000:] + deployed.stderr[-2000:]
    params = {"letsdance_root": str(root), "letsdance_fps": 30, "cache_root": f"{bucket}/cache",
              "output_root": f"{bucket}/out", "num_shards": 2, "config": {"mesh_recovery": ORCHESTRATION_MESH}}
    runs = [run_deployment("annotate/letsdance", parameters={"params": {**params, "shard": s}}, timeout=0)
            for s in (0, 1)]
    workers, logs = [], []
    try:
        for i in range(2):  # as two machines: own scratch folder
            logs.append(tmp_path / f"worker{i}.log")
            workers.append(subprocess.Popen([*prefect, "worker", "start", "--pool", pool, "--limit", "1"], cwd=ROOT,
                                            env={**env, "ANTHROTAP_SCRATCH": str(tmp_path / f"machine{i}")},
                                            stdout=open(logs[-1], "w"), stderr=subprocess.STDOUT))
        import anyio

        async def states():
            async with get_client() as client:
                return [await client.read_flow_run(r.id) for r in runs]

        deadline = time.monotonic() + 400
        while time.monotonic() < deadline:
            finished = anyio.run(states)
            if all(f.state and f.state.is_final() for f in finished):
                break
            time.sleep(2)
        assert all(f.state.is_completed() for f in finished), [(f.name, f.state) for f in finished]
    finally:
        for proc in workers:  # a worker stops on SIGINT
            if proc.poll() is None:
                proc.send_signal(2)
        for proc in workers:
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                stop_process(proc)
    # each worker ran one of the two flow runs (a worker may also try a run the other took first:
    # the server refuses that submission, and the worker logs it as aborted)
    import re

    ran = []
    for log in logs:
        text = log.read_text()
        ran.append(set(re.findall(r"submitting flow run '([0-9a-f-]{36})'", text))
                   - set(re.findall(r"Aborted submission of flow run '([0-9a-f-]{36})'", text)))
    assert sorted(map(len, ran)) == [1, 1] and ran[0] | ran[1] == {str(r.id) for r in runs}, ran
    fs, base = fsspec.url_to_fs(bucket)
    done = []
    for s in (0, 1):
        summary = json.loads(fs.cat_file(f"{base}/out/summary.shard-{s}-of-2.json"))
        assert not summary["failed"], summary["failed"]
        done += [v["name"] for v in summary["videos"]]
    assert sorted(done) == clips  # every clip once, in one shard
    assert not fs.exists(f"{base}/out/summary.json")
