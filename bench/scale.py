"""Scale-out: videos per minute of the annotate flow on a real Dask cluster (a ``dask scheduler``
and 1, 2, 4 ``dask worker`` processes started on loopback, each with its own scratch folder) with
the cache, inputs and outputs on a local S3-compatible server (moto, its own process); the bytes
each video moves to and from the store (counted by a TCP relay in front of the server); and the
object store's overhead against a local cache root on the same videos with the same cluster.

Every configuration starts from a fresh bucket / cache (cold); the Prefect server is the test
harness's (in-process SQLite). Videos: rendered synthetic scenes (``person`` style so the
detector fires; 1-3 people), default mesh recovery.

    .venv/bin/python bench/scale.py [--videos 8] [--frames 48] [--size 320x180] [--workers 1 2 4] [--json out.json]
    .venv/bin/python bench/scale.py --part overheads [--frames 48] [--size 320x180]
"""

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class CountingRelay:
    """A TCP relay on 127.0.0.1 that forwards to ``target`` and counts bytes each way."""

    def __init__(self, target_port: int):
        self.target = ("127.0.0.1", target_port)
        self.sent = self.received = 0  # sent: client -> store (uploads); received: store -> client
        self.requests = 0  # HTTP requests (request lines seen client -> store)
        self._lock = threading.Lock()
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(256)
        self.port = self.sock.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.target)
            threading.Thread(target=self._pump, args=(client, upstream, "sent"), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, "received"), daemon=True).start()

    def _pump(self, src, dst, field):
        try:
            while data := src.recv(1 << 16):
                dst.sendall(data)
                with self._lock:
                    setattr(self, field, getattr(self, field) + len(data))
                    if field == "sent":
                        self.requests += data.count(b" HTTP/1.1\r\n")
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def reset(self):
        with self._lock:
            self.sent = self.received = self.requests = 0


def make_videos(folder: Path, n: int, frames: int, size: tuple[int, int]) -> list[Path]:
    from anthrotap.body import load_body_model
    from anthrotap.export import write_video
    from anthrotap.synth import SceneConfig, generate_scene, render_scene

    body = load_body_model()
    paths = []
    for i in range(n):
        scene = generate_scene(SceneConfig(n_people=1 + i % 3, n_frames=frames, width=size[0], height=size[1],
                                           seed=100 + i), body)
        paths.append(write_video(folder / f"clip{i:03d}.mp4", render_scene(scene, body.rest_vertices, style="person"),
                                 30.0))
    return paths


def start_cluster(n: int, work: Path, env: dict):
    from storage.testing import free_port

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    threads = max(1, (os.cpu_count() or 1) // n)
    for i in range(n):
        machine = work / f"machine{i}"
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1", "--no-nanny", "--host",
             "127.0.0.1", "--no-dashboard", "--local-directory", str(machine / "dask")],
            env={**env, "ANTHROTAP_SCRATCH": str(machine / "scratch"), "ANTHROTAP_THREADS": str(threads)},
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    from distributed import Client

    with Client(address, timeout=60) as client:
        client.wait_for_workers(n, timeout=180)
        client.run(_warm)  # every worker loads its libraries and models before the clock starts
    return address, procs


def _warm() -> None:
    """Import the pipeline, load the body model, run the detector once and connect to the store (the
    cold start every worker pays once, not per video)."""
    import numpy as np

    import flows.annotate  # noqa: F401
    from anthrotap.body import load_body_model
    from anthrotap.mesh.detect import detect_people

    load_body_model()
    detect_people(np.zeros((2, 180, 320, 3), np.uint8), 30.0)
    if os.environ.get("AWS_ENDPOINT_URL"):  # the S3 client's imports and first connection
        import fsspec

        fsspec.filesystem("s3").ls("")


def stop_cluster(procs):
    from storage.testing import stop_process

    for proc in reversed(procs):
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    for proc in reversed(procs):
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            stop_process(proc)


def run_config(label, inputs, cache_root, output_root, address, n_videos):
    from flows.annotate import AnnotateParameters, annotate

    params = AnnotateParameters(inputs=inputs, cache_root=cache_root, output_root=output_root, dask_address=address)
    t0 = time.perf_counter()
    summary = annotate(params)
    sec = time.perf_counter() - t0
    per_video = [sum(v["seconds"].values()) for v in summary["videos"]]
    row = {"seconds": round(sec, 1), "videos_per_min": round(60 * n_videos / sec, 2), "done": summary["videos_done"],
           "failed": len(summary["failed"]), "stage_seconds_per_video_median": round(statistics.median(per_video), 2)}
    print(f"{label}: {sec:.1f} s, {row['videos_per_min']:.2f} videos/min, {summary['videos_done']} done, "
          f"{len(summary['failed'])} failed, stage time per video (median) {row['stage_seconds_per_video_median']} s",
          flush=True)
    return row


def overheads(args, size) -> dict:
    """What grows with the number of machines besides the store: Prefect API requests per video
    (a CLI run, i.e. the Prefect-worker route with a subflow and eight task runs per video, through
    a counting relay in front of the API) and the Dask scheduler's rate on no-op tasks."""
    from prefect.settings import get_current_settings
    from prefect.testing.utilities import prefect_test_harness

    from storage.testing import free_port

    work = Path(tempfile.mkdtemp(prefix="anthrotap-bench-scale-"))
    figures = {}
    try:
        videos = make_videos(work, 2, args.frames, size)
        with prefect_test_harness(server_startup_timeout=120):
            api = get_current_settings().api.url
            relay = CountingRelay(int(api.rsplit(":", 1)[1].split("/")[0]))
            env = {**os.environ, "PREFECT_API_URL": f"http://127.0.0.1:{relay.port}/api"}
            t0 = time.perf_counter()
            done = subprocess.run([sys.executable, "-m", "anthrotap.cli", "annotate", *map(str, videos), "--out",
                                   str(work / "out"), "--cache", str(work / "cache")], env=env, cwd=ROOT,
                                  capture_output=True, text=True, timeout=1200)
            assert done.returncode == 0, done.stderr[-2000:]
            sec = time.perf_counter() - t0
            figures["prefect_requests_per_video"] = relay.requests // len(videos)
            figures["prefect_bytes_per_video"] = (relay.sent + relay.received) // len(videos)
            figures["prefect_requests_per_s_of_run"] = round(relay.requests / sec, 1)
            print(f"Prefect API (CLI route: subflow + 8 task runs per video, {args.frames} frames at {args.size}): "
                  f"{figures['prefect_requests_per_video']} requests and {figures['prefect_bytes_per_video'] / 1e3:.0f} kB "
                  f"per video, {figures['prefect_requests_per_s_of_run']} requests/s while running", flush=True)
        port = free_port()
        address = f"tcp://127.0.0.1:{port}"
        procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                   "--port", str(port), "--no-dashboard"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)]
        procs += [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                    "--no-nanny", "--host", "127.0.0.1", "--no-dashboard", "--local-directory",
                                    str(work / f"dask{i}")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                  for i in range(2)]
        try:
            from distributed import Client

            with Client(address, timeout=60) as client:
                client.wait_for_workers(2, timeout=120)
                rates = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    client.gather(client.map(_noop, range(5000), pure=False))
                    rates.append(5000 / (time.perf_counter() - t0))
            figures["dask_noop_tasks_per_s_median"] = round(statistics.median(rates))
            print(f"Dask scheduler: {figures['dask_noop_tasks_per_s_median']} no-op tasks/s (median of 3 x 5,000, "
                  f"2 workers on loopback)", flush=True)
        finally:
            stop_cluster(procs)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return figures


def _noop(i):
    return i


def main():
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # stopped like Ctrl-C: servers and workers end too
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--videos", type=int, default=8)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--size", default="320x180")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--part", choices=["cluster", "overheads"], default="cluster",
                        help="cluster: videos/min, bytes and requests to the store; overheads: Prefect API requests "
                             "per video and the Dask scheduler's task rate")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    if args.part == "overheads":
        figures = overheads(args, size)
        print(json.dumps(figures, indent=1))
        if args.json:
            args.json.write_text(json.dumps(figures, indent=1))
        return
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    from prefect.settings import get_current_settings
    from prefect.testing.utilities import prefect_test_harness

    from storage.testing import S3_ENV, start_s3_server, stop_process

    work = Path(tempfile.mkdtemp(prefix="anthrotap-bench-scale-"))
    store, _ = start_s3_server()
    relay = CountingRelay(int(store.args[-1]))
    os.environ.update(S3_ENV, AWS_ENDPOINT_URL=f"http://127.0.0.1:{relay.port}",
                      ANTHROTAP_SCRATCH=str(work / "flow-scratch"))
    import fsspec

    fs = fsspec.filesystem("s3")
    try:
        videos = make_videos(work, args.videos, args.frames, size)
        input_bytes = sum(v.stat().st_size for v in videos)
        figures = {"videos": args.videos, "frames_per_video": args.frames, "size": args.size,
                   "cores": os.cpu_count(), "configs": {}}
        print(f"{args.videos} videos of {args.frames} frames at {args.size} ({input_bytes / 1e6:.2f} MB), "
              f"{os.cpu_count()} cores; cold (fresh store or cache) each time", flush=True)
        with prefect_test_harness(server_startup_timeout=120):
            env = {**os.environ, "PREFECT_API_URL": get_current_settings().api.url}
            for n in args.workers:
                bucket = f"scale-w{n}"
                fs.mkdir(bucket)
                inputs = []
                for v in videos:
                    fs.put_file(str(v), f"{bucket}/inputs/{v.name}")
                    inputs.append(f"s3://{bucket}/inputs/{v.name}")
                address, procs = start_cluster(n, work / f"w{n}", env)
                try:
                    relay.reset()
                    row = run_config(f"{n} worker(s), S3 store", inputs, f"s3://{bucket}/cache", f"s3://{bucket}/out",
                                     address, args.videos)
                    row["bytes_to_store_per_video"] = relay.sent // args.videos
                    row["bytes_from_store_per_video"] = relay.received // args.videos
                    row["requests_per_video"] = relay.requests // args.videos
                    row["store_bytes_per_video"] = {
                        "cache": sum(fs.du(f"{bucket}/cache/entries", total=False).values()) // args.videos,
                        "outputs": sum(fs.du(f"{bucket}/out", total=False).values()) // args.videos}
                    print(f"  moved per video: {row['bytes_to_store_per_video'] / 1e6:.2f} MB to the store, "
                          f"{row['bytes_from_store_per_video'] / 1e6:.2f} MB from it, {row['requests_per_video']} "
                          f"requests; stored per video "
                          f"{row['store_bytes_per_video']['cache'] / 1e6:.2f} MB cache + "
                          f"{row['store_bytes_per_video']['outputs'] / 1e6:.2f} MB outputs", flush=True)
                    figures["configs"][f"s3_workers_{n}"] = row
                    if n == args.workers[0]:  # the baseline: the same warm cluster, a local cache and output root
                        local = run_config(f"{n} worker(s), local cache", [str(v) for v in videos],
                                           str(work / f"local-cache-{n}"), str(work / f"local-out-{n}"), address,
                                           args.videos)
                        figures["configs"][f"local_workers_{n}"] = local
                        figures["store_overhead_ratio"] = round(row["seconds"] / local["seconds"], 3)
                        print(f"  object store vs local cache, {n} worker(s): x{figures['store_overhead_ratio']}",
                              flush=True)
                finally:
                    stop_cluster(procs)
        base = figures["configs"][f"s3_workers_{args.workers[0]}"]["seconds"]
        figures["speedup"] = {n: round(base / figures["configs"][f"s3_workers_{n}"]["seconds"], 3) for n in args.workers}
        print("speed-up vs", args.workers[0], "worker(s):", figures["speedup"])
        print(json.dumps(figures, indent=1))
        if args.json:
            args.json.write_text(json.dumps(figures, indent=1))
    finally:
        stop_process(store)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
