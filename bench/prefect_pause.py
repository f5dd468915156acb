"""Prefect's server on SQLite and short runs: how often a request gets ``503 Service
Unavailable`` (SQLite ``database is locked`` inside the server), each costing a 2 s back-off in
Prefect's client, and what a fully cached dataset run costs per video because of it.

A dataset of ``--videos`` copies of a short clip (``--frames`` frames at ``--max-side`` px)
goes through the ``annotate`` flow on Prefect's test-harness server (SQLite), or the server at
``--api-url`` (e.g. one on PostgreSQL); after one run
that fills the cache, ``--repeats`` fully cached runs are timed. Every HTTP reply of Prefect's
clients (sync and async) is counted here; the baseline is the same dataset's run time less
2 s per 503, i.e. what the run would take without the back-offs.

    .venv/bin/python bench/prefect_pause.py [--videos 8] [--frames 20] [--repeats 3]
"""

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def count_replies(counter: Counter) -> None:
    """Count every reply of httpx's clients (Prefect's API calls) by status and path."""
    import httpx

    sync_send, async_send = httpx.Client.send, httpx.AsyncClient.send

    def note(request, reply):
        counter["requests"] += 1
        if reply.status_code == 503:
            counter[f"503 {request.method} {request.url.path}"] += 1
        return reply

    def send(self, request, *args, **kwargs):
        return note(request, sync_send(self, request, *args, **kwargs))

    async def asend(self, request, *args, **kwargs):
        return note(request, await async_send(self, request, *args, **kwargs))

    httpx.Client.send, httpx.AsyncClient.send = send, asend


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--videos", type=int, default=8)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--max-side", type=int, default=160)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--api-url", help="a running Prefect server's API (http://127.0.0.1:PORT/api) instead of the "
                        "test harness's temporary SQLite one, e.g. a server on PostgreSQL")
    args = parser.parse_args()
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    counter: Counter = Counter()
    count_replies(counter)
    from prefect.testing.utilities import prefect_test_harness

    from anthrotap.annotate import AnnotateConfig
    from anthrotap.video import DecodeConfig
    from flows.annotate import AnnotateParameters, annotate

    work = Path(tempfile.mkdtemp(prefix="anthrotap-bench-pause-"))
    try:
        videos = []
        for i in range(args.videos):  # distinct names, one content: one cache entry per stage
            videos.append(work / f"clip{i}.mp4")
            shutil.copy(ROOT / "data" / "samples" / "sports2d_demo.mp4", videos[-1])
        params = AnnotateParameters(inputs=[str(v) for v in videos], output_root=str(work / "out"),
                                    cache_root=str(work / "cache"), config=AnnotateConfig(
                                        decode=DecodeConfig(max_side=args.max_side, max_frames=args.frames),
                                        export={"min_training_frames": 0}))
        runs = []
        from prefect.settings import PREFECT_API_URL, temporary_settings

        server = temporary_settings({PREFECT_API_URL: args.api_url}) if args.api_url else \
            prefect_test_harness(server_startup_timeout=120)
        with server:
            annotate(params)  # fills the cache
            for _ in range(args.repeats):
                counter.clear()
                t0 = time.perf_counter()
                annotate(params)
                seconds = time.perf_counter() - t0
                n503 = sum(v for k, v in counter.items() if k.startswith("503"))
                runs.append({"seconds": round(seconds, 2), "requests": counter["requests"], "replies_503": n503,
                             "per_path": {k: v for k, v in counter.items() if k.startswith("503")}})
                print(json.dumps(runs[-1]), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    s = np.median([r["seconds"] for r in runs])
    n = np.median([r["replies_503"] for r in runs])
    where = args.api_url or "the test harness's SQLite server"
    print(f"{where}: fully cached run of {args.videos} videos ({args.frames} frames at {args.max_side} px): median {s:.2f} s = "
          f"{s / args.videos:.2f} s per video; 503 replies {n:g} per run; without the 2 s back-offs "
          f"(baseline) {max(s - 2 * n, 0) / args.videos:.2f} s per video")


if __name__ == "__main__":
    main()
