"""Label-quality benchmark on synthetic scenes with exact ground truth.

Runs projection, visibility, flow and filtering on a fixed set of scenes (with and without
scene occluders, with and without HMR-like corruption) and prints, before and after filtering:
visibility accuracy, delta0..delta4 / delta_avg of labelled-visible points at the 256-px scale,
the share of erroneous transitions among labelled ones, complexity and diversity; plus the share
of erroneous transitions the filter removes, the share of good ones it keeps, and tracks kept.

It then sweeps the filter thresholds (the expensive stages run once per scene) and reports the
setting that keeps the most good transitions while leaving at most ``--max-error-share`` of
erroneous transitions among the labelled ones, next to the shipped defaults.

    .venv/bin/python bench/label_quality.py [--frames 48] [--sweep] [--json out.json]
"""

import argparse
import itertools
import json
import time

import numpy as np

from anthrotap.body import load_body_model
from anthrotap.filtering import FilterParams, filter_tracks, training_visibility
from anthrotap.flow import FlowConfig, compute_flows
from anthrotap.pipeline import Annotation, TrackConfig, annotate_meshes, sample_track_vertices
from anthrotap.synth import OracleConfig, SceneConfig, generate_scene, oracle_meshes, render_scene
from anthrotap.synth.evaluate import ground_truth_tracks, label_quality

SCENES = {
    "2p clean": (dict(n_people=2, n_occluders=0, seed=11), OracleConfig.exact()),
    "3p hmr-noise": (dict(n_people=3, n_occluders=0, seed=12), OracleConfig(seed=1)),
    "3p occluders": (dict(n_people=3, n_occluders=2, seed=13), OracleConfig.exact()),
    "3p occl+noise+cam": (dict(n_people=3, n_occluders=2, camera_motion=True, seed=14), OracleConfig(seed=2)),
    "4p occl+noise": (dict(n_people=4, n_occluders=3, seed=15), OracleConfig(seed=3, burst_rate=5.0)),
}
GRID = {
    "tau_dist": (0.5, 1.0, 1.5, 2.0, 3.0),
    "eps_norm": (0.5, 1.0, 2.0),
    "delta_cons": (1.0, 2.0),
    "tau_ratio": (0.2, 0.3, 0.5),
}


def prepare(body, name, scene_kw, oracle, frames, ids, flow_config):
    config = SceneConfig(n_frames=frames, **scene_kw)
    scene = generate_scene(config, body)
    video = render_scene(scene, body.rest_vertices)
    meshes = oracle_meshes(scene, body, oracle)
    start = time.perf_counter()
    flows = compute_flows(video, flow_config)
    t_flow = time.perf_counter() - start
    start = time.perf_counter()
    annotation = annotate_meshes(meshes.vertices, meshes.tracked, scene.faces, scene.intrinsics, ids, flows=flows)
    t_ann = time.perf_counter() - start
    truth = ground_truth_tracks(scene, ids)
    return dict(name=name, size_hw=(config.height, config.width), flows=flows, annotation=annotation, truth=truth,
                seconds=dict(flow=t_flow, visibility_filter=t_ann))


def refilter(prepared, params: FilterParams) -> dict:
    ann = prepared["annotation"]
    proj = ann.projected
    fwd, bwd = prepared["flows"]
    result = filter_tracks(proj.tracks, proj.tracked, ann.visible, fwd, bwd, params)
    new = Annotation(proj, ann.visible, result, training_visibility(result, proj.tracked, ann.visible))
    return label_quality(new, prepared["truth"], prepared["size_hw"])


def fmt(x, digits=3):
    return "   nan" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def print_table(rows: dict, title: str) -> None:
    print(f"\n## {title}\n")
    cols = ["vis acc", "d0", "d1", "d2", "d3", "d4", "d_avg", "err share", "points", "complex", "divers"]
    print(f"| scene | stage | {' | '.join(cols)} |")
    print("|" + "---|" * (len(cols) + 2))
    for name, q in rows.items():
        for stage in ("before", "after"):
            s = q[stage]
            vals = [s["visibility_accuracy"], s["delta0"], s["delta1"], s["delta2"], s["delta3"], s["delta4"],
                    s["delta_avg"], s["erroneous_share"]]
            cells = [fmt(v) for v in vals] + [str(s["labelled_points"]), fmt(s["complexity"]), fmt(s["diversity"])]
            print(f"| {name} | {stage} | {' | '.join(cells)} |")
    print("\n| scene | erroneous removed | good kept | tracks kept | erroneous / good transitions |")
    print("|---|---|---|---|---|")
    for name, q in rows.items():
        print(f"| {name} | {fmt(q['erroneous_removed'])} | {fmt(q['good_kept'])} | {fmt(q['tracks_kept'])} | "
              f"{q['erroneous_transitions']} / {q['good_transitions']} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--tracks-per-person", type=int, default=300)
    parser.add_argument("--flow-preset", default="medium")
    parser.add_argument("--sweep", action="store_true", help="sweep the filter thresholds")
    parser.add_argument("--max-error-share", type=float, default=0.02)
    parser.add_argument("--json", help="write all figures to this file")
    args = parser.parse_args()

    body = load_body_model()
    ids = sample_track_vertices(body.rest_vertices, TrackConfig(vertices_per_person=args.tracks_per_person))
    flow_config = FlowConfig(preset=args.flow_preset)
    prepared = []
    for name, (scene_kw, oracle) in SCENES.items():
        start = time.perf_counter()
        prepared.append(prepare(body, name, scene_kw, oracle, args.frames, ids, flow_config))
        print(f"prepared {name}: {time.perf_counter() - start:.1f} s "
              f"(flow {prepared[-1]['seconds']['flow']:.1f} s, visibility+filter "
              f"{prepared[-1]['seconds']['visibility_filter']:.1f} s)", flush=True)

    shipped = FilterParams()
    report = {"shipped": shipped.model_dump(), "frames": args.frames}
    rows = {p["name"]: refilter(p, shipped) for p in prepared}
    report["shipped_table"] = rows
    print_table(rows, f"Shipped defaults {shipped.model_dump()}")

    lenient = shipped.model_copy(update={"invalid_needs_reliable": True})
    rows_lenient = {p["name"]: refilter(p, lenient) for p in prepared}
    report["invalid_needs_reliable_table"] = rows_lenient
    print("\n## Dropping e = 1 transitions only where c = 1 (invalid_needs_reliable) vs the paper's rule\n")
    print("| scene | good kept (paper / c=1 only) | err share after | delta_avg after | labelled points |")
    print("|---|---|---|---|---|")
    for name in rows:
        a, b = rows[name], rows_lenient[name]
        print(f"| {name} | {fmt(a['good_kept'])} / {fmt(b['good_kept'])} | {fmt(a['after']['erroneous_share'], 4)} / "
              f"{fmt(b['after']['erroneous_share'], 4)} | {fmt(a['after']['delta_avg'])} / {fmt(b['after']['delta_avg'])} | "
              f"{a['after']['labelled_points']} / {b['after']['labelled_points']} |")

    if args.sweep:
        results = []
        for values in itertools.product(*GRID.values()):
            params = FilterParams(**dict(zip(GRID, values)))
            qs = [refilter(p, params) for p in prepared]
            results.append(dict(
                params=params.model_dump(),
                good_kept=float(np.mean([q["good_kept"] for q in qs])),
                erroneous_removed=float(np.nanmean([q["erroneous_removed"] for q in qs])),
                error_share=float(np.nanmean([q["after"]["erroneous_share"] for q in qs])),
                delta_avg=float(np.nanmean([q["after"]["delta_avg"] for q in qs])),
                tracks_kept=float(np.mean([q["tracks_kept"] for q in qs])),
            ))
        ok = [r for r in results if r["error_share"] <= args.max_error_share]
        ok.sort(key=lambda r: -r["good_kept"])
        print(f"\n## Sweep: {len(results)} settings, {len(ok)} with mean erroneous share <= {args.max_error_share}\n")
        print("| tau_dist | eps_norm | delta_cons | tau_ratio | good kept | erroneous removed | err share after | delta_avg after | tracks kept |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in ok[:10]:
            p = r["params"]
            print(f"| {p['tau_dist']} | {p['eps_norm']} | {p['delta_cons']} | {p['tau_ratio']} | {fmt(r['good_kept'])} | "
                  f"{fmt(r['erroneous_removed'])} | {fmt(r['error_share'], 4)} | {fmt(r['delta_avg'])} | {fmt(r['tracks_kept'])} |")
        report["sweep"] = results
        if ok:
            best = FilterParams(**ok[0]["params"])
            report["best"] = best.model_dump()
            rows = {p["name"]: refilter(p, best) for p in prepared}
            report["best_table"] = rows
            print_table(rows, f"Best setting of the sweep {best.model_dump()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
