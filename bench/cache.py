"""Cache benchmark: wall time of a cold run, a fully cached run and a filter-only re-run of the
annotate flow (real Prefect server, Zarr cache on disk), as ratios measured in one run; bytes per
video frame per stage; what storing flow quantised (float16, 1/64 px) changes in the
filter's decisions; and the frames' codec (Blosc lz4 alone, as stored) beside lz4 with bit
shuffle (the codec before 2026-12-21) on the same frames.

Target: the filter-only re-run (a new filter setting, into the same output folder) costs at most
3% of the cold run. The replies of 503 that Prefect's server sends during the cached and
filter-only runs are counted: each one is a ~2 s back-off in Prefect's client
(``bench/prefect_pause.py``).

    .venv/bin/python bench/cache.py [--frames 90] [--repeats 3] [--json out.json] [--profile out.prof]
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


def stored_flow_agreement(frames) -> dict:
    """Filter decisions with float32 flow vs the quantised float16 copy the cache stores (tracks
    that follow the flow with noise, so that many transitions lie near the thresholds)."""
    from anthrotap.filtering import filter_tracks
    from anthrotap.flow import compute_flows, quantise_flow

    fwd, bwd = compute_flows(frames)
    T, H, W = frames.shape[0], frames.shape[1], frames.shape[2]
    rng = np.random.default_rng(0)
    N = 2000
    x = np.empty((N, T, 2), np.float32)
    x[:, 0] = rng.uniform([0, 0], [W - 1, H - 1], (N, 2))
    from anthrotap.sampling import bilinear_sample

    for t in range(T - 1):  # follow the flow, plus noise so that some transitions are erroneous
        step, _ = bilinear_sample(fwd[t], x[:, t])
        x[:, t + 1] = x[:, t] + step + rng.normal(0, 0.6, (N, 2))
    tracked = np.ones((N, T), bool)
    a = filter_tracks(x, tracked, tracked, fwd, bwd)
    qf, qb = quantise_flow(fwd), quantise_flow(bwd)
    b = filter_tracks(x, tracked, tracked, qf, qb)
    return {"transitions_same": float((a.valid_transition == b.valid_transition).mean()),
            "erroneous_flags_same": float((a.erroneous == b.erroneous).mean()),
            "tracks_kept_same": float((a.keep == b.keep).mean()),
            "max_abs_flow_error_px": float(max(np.abs(fwd - qf).max(), np.abs(bwd - qb).max()))}


def frame_codecs(frames, chunk: int = 6) -> dict:
    """Compression ratio and seconds to compress / decompress the frames in ``chunk``-frame
    chunks (the cache's chunking of decoded frames): Blosc lz4 alone and with bit shuffle."""
    from numcodecs import Blosc

    chunks = [np.ascontiguousarray(frames[s:s + chunk]) for s in range(0, len(frames), chunk)]
    out = {}
    for name, shuffle in (("lz4", Blosc.NOSHUFFLE), ("lz4_bitshuffle", Blosc.BITSHUFFLE)):
        codec = Blosc("lz4", 5, shuffle)
        t0 = time.perf_counter()
        packed = [codec.encode(c) for c in chunks]
        t1 = time.perf_counter()
        for b in packed:
            codec.decode(b)
        t2 = time.perf_counter()
        out[name] = {"ratio": round(frames.nbytes / sum(len(b) for b in packed), 3),
                     "compress_s": round(t1 - t0, 3), "decompress_s": round(t2 - t1, 3)}
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--repeats", type=int, default=3, help="cached and filter-only runs are repeated (medians)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--profile", type=Path, help="cProfile the last filter-only run into this file and print "
                        "its 30 costliest calls (cumulative)")
    args = parser.parse_args()
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    from prefect.testing.utilities import prefect_test_harness

    from anthrotap.annotate import AnnotateConfig
    from anthrotap.filtering import FilterParams
    from anthrotap.video import DecodeConfig, read_frames
    from flows.annotate import AnnotateParameters, annotate
    from storage import open_cache

    sys.path.insert(0, str(ROOT / "bench"))
    from prefect_pause import count_replies

    replies: Counter = Counter()
    count_replies(replies)
    work = Path(tempfile.mkdtemp(prefix="anthrotap-bench-cache-"))
    video = ROOT / "data" / "samples" / "sports2d_demo.mp4"
    # every output written (also for clips shorter than the loader's 95 frames): the export is measured whole
    config = AnnotateConfig(decode=DecodeConfig(max_side=640, max_frames=args.frames), export={"min_training_frames": 0})
    params = AnnotateParameters(inputs=[str(video)], output_root=str(work / "out"), cache_root=str(work / "cache"),
                                config=config)
    figures: dict = {}
    try:
        with prefect_test_harness(server_startup_timeout=120):
            annotate(AnnotateParameters(inputs=[str(video)], output_root=str(work / "warm"),
                                        cache_root=str(work / "warm_cache"),
                                        config=AnnotateConfig(decode=DecodeConfig(max_side=64, max_frames=3))))  # imports, models
            t0 = time.perf_counter()
            cold = annotate(params)
            cold_s = time.perf_counter() - t0
            replies.clear()  # from here: the cached and filter-only runs
            cached, filter_only = [], []
            for i in range(args.repeats):  # fully cached runs first: a filter change rewrites the label files
                t0 = time.perf_counter()
                warm = annotate(params)
                cached.append(time.perf_counter() - t0)
                assert all(warm["videos"][0]["cache_hit"].values())
            for i in range(args.repeats):
                # a new filter setting, into the same output folder (a user tuning the filter): the
                # source video copy and the mesh overlay do not depend on it and are kept
                retuned = params.model_copy(update={"config": config.model_copy(
                    update={"filtering": FilterParams(tau_dist=1.5 + 0.25 * i)})})
                profiler = None
                if args.profile and i == args.repeats - 1:
                    import cProfile

                    profiler = cProfile.Profile()
                    profiler.enable()
                t0 = time.perf_counter()
                again = annotate(retuned)
                filter_only.append(time.perf_counter() - t0)
                if profiler:
                    profiler.disable()
                    profiler.dump_stats(str(args.profile))
                hits = again["videos"][0]["cache_hit"]
                assert hits["mesh_recovery"] and hits["flow"] and not hits["filtering"]
        T = cold["videos"][0]["frames"]
        per_stage: dict = {}
        for row in open_cache(params.cache_root).entries():
            per_stage.setdefault(row["stage"], []).append(row["bytes"])
        figures = {
            "frames": T, "cold_s": round(cold_s, 2), "cached_s_median": round(float(np.median(cached)), 2),
            "filter_only_s_median": round(float(np.median(filter_only)), 2),
            "cached_over_cold": round(float(np.median(cached)) / cold_s, 4),
            "filter_only_over_cold": round(float(np.median(filter_only)) / cold_s, 4),
            "cold_stage_seconds": cold["videos"][0]["seconds"],
            "filter_only_stage_seconds": again["videos"][0]["seconds"],
            "rerun_replies_503": sum(n for k, n in replies.items() if k.startswith("503")),
            "rerun_requests": replies["requests"],
            "bytes_per_frame_per_stage": {s: round(float(np.median(b)) / T) for s, b in sorted(per_stage.items())},
        }
        frames, _ = read_frames(video, DecodeConfig(max_side=640, max_frames=args.frames))
        figures["frame_codecs"] = frame_codecs(frames)
        figures["stored_flow"] = stored_flow_agreement(frames[:40])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(figures, indent=1))
    if args.profile:
        import pstats

        pstats.Stats(str(args.profile)).sort_stats("cumulative").print_stats(30)
    ok = figures["filter_only_over_cold"] <= 0.03
    print(f"filter-only re-run / cold = {figures['filter_only_over_cold']:.3f} (target <= 0.03: {'met' if ok else 'NOT met'})")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
