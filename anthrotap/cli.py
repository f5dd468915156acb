"""Command-line interface: ``anthrotap prepare | demo | annotate | convert-hmr``."""

import contextlib
import logging
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help="AnthroTAP: pseudo-labelled point tracks from videos of people.")


@app.callback()
def main(verbose: bool = typer.Option(False, "--verbose", "-v", help="log every stage")) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


@app.command()
def prepare() -> None:
    """Build the Anny body model cache (first run: minutes, then pruned) and the BlazePose bundle."""
    from .body import prepare_cache
    from .mesh.pose_bundle import ensure_pose_bundle

    typer.echo(f"body model ready (cache {prepare_cache()})")
    typer.echo(f"pose landmarker bundle ready ({ensure_pose_bundle()})")


@app.command()
def demo(
    out: Path = typer.Option(Path("outputs/demo"), help="output root"),
    people: int = typer.Option(2, min=1, max=4, help="people in the scene"),
    frames: int = typer.Option(48, min=2, help="frames to render"),
    seed: int = typer.Option(0, help="scene seed"),
    backend: str = typer.Option("oracle", help="mesh recovery: oracle (true meshes + HMR-like errors) or fit"),
) -> None:
    """Render a small synthetic scene, annotate it and write the .npy, TAP-Vid pickle and overlay."""
    from .demo import DemoConfig, run_synthetic_demo
    from .synth import SceneConfig

    base = DemoConfig()
    scene = SceneConfig(**{**base.scene.model_dump(), "n_people": people, "n_frames": frames, "seed": seed})
    summary = run_synthetic_demo(out, DemoConfig(**{**base.model_dump(), "scene": scene, "backend": backend}))
    q = summary["label_quality"]
    typer.echo(f"annotated {summary['frames']} frames, {summary['people']} people: "
               f"{summary['tracks_kept']}/{summary['tracks']} tracks kept, "
               f"{summary['outputs']['tracks_exported']} exported")
    typer.echo(f"label accuracy vs ground truth (256 px): delta_avg {q['before']['delta_avg']:.3f} before, "
               f"{q['after']['delta_avg']:.3f} after filtering; erroneous transitions removed "
               f"{q['erroneous_removed']:.1%}, good kept {q['good_kept']:.1%}")
    for key, value in summary["outputs"].items():
        if key != "tracks_exported":
            typer.echo(f"  {key}: {value}")


@app.command()
def annotate(
    paths: list[str] = typer.Argument(None, help="video files or frame folders (or video URLs: s3://bucket/a.mp4)"),
    letsdance: Path = typer.Option(None, help="a Let's Dance root (rgb/<category>/<clip>_<NNNN>.jpg)"),
    letsdance_fps: float = typer.Option(10.0, help="frame rate of the Let's Dance frames (AnthroTAP reads them at 10)"),
    shard: int = typer.Option(0, min=0, help="annotate only this shard of the inputs (0 .. num_shards-1)"),
    num_shards: int = typer.Option(1, min=1, help="split the inputs by a stable hash of each name (one shard per machine)"),
    out: str = typer.Option("outputs/annotate", help="output root: a folder or an fsspec URL (s3://bucket/prefix)"),
    cache: str = typer.Option(".cache/stages", help="stage cache root (Zarr): a folder or an fsspec URL"),
    config: Path = typer.Option(None, help="JSON file with AnnotateConfig fields (every stage's settings)"),
    backend: str = typer.Option(None, help="mesh recovery backend: fit | precomputed"),
    precomputed: Path = typer.Option(None, help="schema .npz of precomputed HMR results (one video)"),
    smpl_model: Path = typer.Option(None, help="converted SMPL .npz for SMPL results"),
    max_side: int = typer.Option(None, help="decode frames to this longest side (default 640)"),
    max_frames: int = typer.Option(None, help="only the first frames"),
    tau_dist: float = typer.Option(None, help="filtering: tau_dist"),
    tau_ratio: float = typer.Option(None, help="filtering: tau_ratio"),
    force: list[str] = typer.Option(None, help="recompute this stage even if cached (repeatable)"),
    tapvid: bool = typer.Option(False, "--tapvid", help="also write TAP-Vid pickles (per clip, and tapvid_dataset.pkl)"),
) -> None:
    """Run the Prefect flow ``annotate`` on videos without a deployment (progress bar per video)."""
    import os

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    from .sources import discover_inputs, discover_letsdance

    with _settings_errors(config):
        cfg = _annotate_config(config, backend, precomputed, smpl_model, max_side, max_frames, tau_dist, tau_ratio)
    sources = discover_inputs([str(p) for p in paths or []])
    if letsdance:
        sources += discover_letsdance(letsdance, letsdance_fps)[0]
    if not sources:
        raise typer.BadParameter("give video files, frame folders or --letsdance ROOT")
    from flows.annotate import AnnotateParameters, annotate_sources, finish_run, shard_of

    if shard >= num_shards:
        raise typer.BadParameter(f"--shard {shard} must be below --num-shards {num_shards}")
    sources = [s for s in sources if num_shards == 1 or shard_of(s.name, num_shards) == shard]
    params = AnnotateParameters(output_root=str(out), cache_root=str(cache), config=cfg, force=list(force or []),
                                tapvid=tapvid, shard=shard, num_shards=num_shards)
    import time

    rows, failures, start = [], [], time.perf_counter()
    with typer.progressbar(sources, label="annotating", item_show_func=lambda s: s.name if s else "") as bar:
        for source in bar:
            summary = annotate_sources([source], params)
            rows += summary["videos"]
            failures += summary["failed"]
            for f in summary["failed"]:
                typer.echo(f"\nFAILED {f['name']}: {f['error']}", err=True)
            for v in summary["videos"]:
                hits = sum(v["cache_hit"].values())
                where = v["outputs"]["labels"] if v["trainable"] else f"not trainable: {v['not_trainable_reason']}"
                typer.echo(f"\n{v['name']}: {v['frames']} frames, {v['people']} people, {v['tracks_kept']}/{v['tracks']}"
                           f" tracks kept, {v['tracks_exported']} exported ({v['labelled_points']} labelled points), "
                           f"{hits}/{len(v['cache_hit'])} stages cached -> {where}")
    total = finish_run(rows, failures, [], time.perf_counter() - start, params)
    typer.echo(f"{len(rows)} videos done, {len(failures)} failed; summary {total['summary_file']}")
    raise typer.Exit(1 if failures else 0)


@app.command("make-sample")
def make_sample(
    video: Path = typer.Argument(Path("data/samples/sports2d_demo.mp4"), help="source clip"),
    root: Path = typer.Option(Path("data/letsdance_sample"), help="Let's Dance-like root to write"),
) -> None:
    """Lay the sample clip out like a Let's Dance root (rgb/<category>/<clip>_<NNNN>.jpg)."""
    from .sample import make_letsdance_sample

    typer.echo(f"sample Let's Dance root: {make_letsdance_sample(video, root)}")


@app.command("convert-hmr")
def convert_hmr(
    source: Path = typer.Argument(..., help="PHALP/4D-Humans .pkl or TokenHMR demo tensors (.pkl/.npz)"),
    out: Path = typer.Argument(..., help="schema .npz to write"),
    kind: str = typer.Option("phalp", help="phalp | tokenhmr"),
    height: int = typer.Option(None, help="video height (phalp)"),
    width: int = typer.Option(None, help="video width (phalp)"),
    trust_pickle: bool = typer.Option(False, "--trust-pickle", help="allow unpickling (pickles run code)"),
) -> None:
    """Convert HMR results to the anthrotap-hmr-v1 .npz schema."""
    import numpy as np

    from .mesh.hmr_import import convert_phalp, convert_tokenhmr, read_pickle, save_hmr_npz

    if source.suffix == ".npz":
        with np.load(source, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    else:
        data = read_pickle(source, trust=trust_pickle)
    if kind == "phalp":
        if height is None or width is None:
            raise typer.BadParameter("--height and --width are needed for PHALP results")
        results = convert_phalp(data, (height, width))
    elif kind == "tokenhmr":
        results = convert_tokenhmr(data)
    else:
        raise typer.BadParameter(f"kind: expected phalp or tokenhmr, got {kind!r}")
    typer.echo(f"wrote {save_hmr_npz(out, results)} ({len(results['frame'])} rows)")


cache_app = typer.Typer(help="The stage cache: ls | du | verify | gc.")
app.add_typer(cache_app, name="cache")
CACHE_OPT = typer.Option(".cache/stages", "--cache", help="stage cache root: a folder or an fsspec URL (s3://bucket/prefix)")


@cache_app.command("ls")
def cache_ls(cache: str = CACHE_OPT) -> None:
    """List entries: stage, key, size, committed."""
    from storage import open_cache

    for row in open_cache(cache).entries():
        typer.echo(f"{row['stage']:14s} {row['key'][:16]}  {row['bytes'] / 1e6:9.2f} MB  "
                   f"{'complete' if row['complete'] else 'INCOMPLETE'}")


@cache_app.command("du")
def cache_du(cache: str = CACHE_OPT) -> None:
    """Bytes per stage."""
    from storage import open_cache

    totals: dict = {}
    for row in open_cache(cache).entries():
        n, b = totals.get(row["stage"], (0, 0))
        totals[row["stage"]] = (n + 1, b + row["bytes"])
    for stage, (n, b) in sorted(totals.items()):
        typer.echo(f"{stage:14s} {n:5d} entries {b / 1e6:10.2f} MB")
    typer.echo(f"{'total':14s} {sum(n for n, _ in totals.values()):5d} entries "
               f"{sum(b for _, b in totals.values()) / 1e6:10.2f} MB")


@cache_app.command("verify")
def cache_verify(cache: str = CACHE_OPT, delete: bool = typer.Option(False, help="delete corrupt entries")) -> None:
    """Check every entry's checksums; exit 1 if any is corrupt."""
    from storage import open_cache

    store = open_cache(cache)
    bad = [r for r in store.entries() if not store.verify(r["stage"], r["key"])]
    for r in bad:
        typer.echo(f"CORRUPT {r['stage']}/{r['key']}", err=True)
        if delete:
            store.delete(r["stage"], r["key"])
    typer.echo(f"{len(bad)} corrupt of {len(store.entries()) + (len(bad) if delete else 0)} entries")
    raise typer.Exit(1 if bad else 0)


@cache_app.command("gc")
def cache_gc(
    paths: list[str] = typer.Argument(None, help="the videos whose current entries to keep (files, folders or URLs)"),
    letsdance: Path = typer.Option(None, help="a Let's Dance root whose current entries to keep"),
    letsdance_fps: float = typer.Option(10.0, help="frame rate those runs gave the Let's Dance frames"),
    out: str = typer.Option("outputs/annotate", help="output root used by those runs"),
    config: Path = typer.Option(None, help="AnnotateConfig JSON of the runs to keep (default config if absent)"),
    cache: str = CACHE_OPT,
    dry_run: bool = typer.Option(False, help="only list what would go"),
) -> None:
    """Delete every entry that the current config does not reference for these inputs."""
    import json

    from .annotate import AnnotateConfig
    from .sources import discover_inputs, discover_letsdance
    from storage import open_cache
    from tasks.plan import plan_keys

    cfg = AnnotateConfig(**(json.loads(config.read_text()) if config else {}))
    sources = discover_inputs([str(p) for p in paths or []])
    if letsdance:
        sources += discover_letsdance(letsdance, letsdance_fps)[0]
    keep = {(stage, key) for s in sources for stage, key in plan_keys(s, cfg, out).items()}
    store = open_cache(cache)
    doomed = [(r["stage"], r["key"]) for r in store.entries() if (r["stage"], r["key"]) not in keep]
    if not dry_run:
        store.gc(keep)
    for stage, key in doomed:
        typer.echo(f"{'would delete' if dry_run else 'deleted'} {stage}/{key}")
    typer.echo(f"{'would keep' if dry_run else 'kept'} {len(keep & {(r['stage'], r['key']) for r in store.entries()})} entries")


@contextlib.contextmanager
def _settings_errors(config_file):
    """Invalid settings end the command with one line per bad field (exit 2), not a traceback."""
    import json

    from pydantic import ValidationError

    try:
        yield
    except json.JSONDecodeError as exc:
        typer.echo(f"error: {config_file}: not valid JSON ({exc})", err=True)
        raise typer.Exit(2)
    except ValidationError as exc:
        where = f" in {config_file}" if config_file else ""
        for err in exc.errors():
            field = ".".join(str(part) for part in err["loc"])
            typer.echo(f"error: invalid setting{where}: {field}: {err['msg']}", err=True)
        raise typer.Exit(2)


def _annotate_config(config, backend, precomputed, smpl_model, max_side, max_frames, tau_dist, tau_ratio):
    """AnnotateConfig from a JSON file and the command-line overrides (validated together)."""
    import json

    from .annotate import AnnotateConfig

    cfg = AnnotateConfig(**(json.loads(config.read_text()) if config else {}))
    updates = {}
    if backend or precomputed or smpl_model:
        updates["mesh_recovery"] = cfg.mesh_recovery.model_copy(update={k: v for k, v in {
            "backend": backend, "precomputed_path": precomputed, "smpl_model_path": smpl_model}.items() if v})
    if max_side or max_frames:
        updates["decode"] = cfg.decode.model_copy(update={k: v for k, v in {
            "max_side": max_side, "max_frames": max_frames}.items() if v})
    if tau_dist is not None or tau_ratio is not None:
        updates["filtering"] = cfg.filtering.model_copy(update={k: v for k, v in {
            "tau_dist": tau_dist, "tau_ratio": tau_ratio}.items() if v is not None})
    return AnnotateConfig(**{**cfg.model_dump(), **{k: v.model_dump() for k, v in updates.items()}})


if __name__ == "__main__":
    app()
