"""Command-line interface: ``anthrotap prepare | demo | annotate | convert-hmr``."""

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
    from .pose_bundle import ensure_pose_bundle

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
    paths: list[Path] = typer.Argument(..., help="video files or frame folders"),
    out: Path = typer.Option(Path("outputs/annotate"), help="output root"),
    backend: str = typer.Option("fit", help="mesh recovery backend: fit | precomputed"),
    precomputed: Path = typer.Option(None, help="schema .npz of precomputed HMR results (one video)"),
    smpl_model: Path = typer.Option(None, help="converted SMPL .npz for SMPL results"),
    max_side: int = typer.Option(640, help="decode frames to this longest side"),
    max_frames: int = typer.Option(None, help="only the first frames"),
) -> None:
    """Annotate real videos in process: meshes, tracks, visibility, filtering, .npy + overlays."""
    from .annotate import AnnotateConfig, annotate_video
    from .errors import AnthroTAPError
    from .mesh_recovery import MeshRecoveryConfig
    from .video import DecodeConfig

    config = AnnotateConfig(decode=DecodeConfig(max_side=max_side, max_frames=max_frames),
                            mesh_recovery=MeshRecoveryConfig(backend=backend, precomputed_path=precomputed,
                                                             smpl_model_path=smpl_model))
    failed = 0
    for path in paths:
        try:
            s = annotate_video(path, out, config)
        except AnthroTAPError as exc:  # one bad video never stops the others
            failed += 1
            typer.echo(f"FAILED {exc}", err=True)
            continue
        typer.echo(f"{path}: {s['frames']} frames, {s['people']} people, "
                   f"{s['tracks_kept']}/{s['tracks']} tracks kept -> {s['outputs']['labels']}")
    raise typer.Exit(1 if failed else 0)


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

    from .hmr_import import convert_phalp, convert_tokenhmr, read_pickle, save_hmr_npz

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


if __name__ == "__main__":
    app()
