"""Command-line interface: ``anthrotap demo`` (the bundled default job)."""

import logging
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, help="AnthroTAP: pseudo-labelled point tracks from videos of people.")


@app.callback()
def main(verbose: bool = typer.Option(False, "--verbose", "-v", help="log every stage")) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


@app.command()
def prepare() -> None:
    """Build the Anny body model cache inside the project (first run: minutes) and prune it."""
    from .body import prepare_cache

    typer.echo(f"body model ready (cache {prepare_cache()})")


@app.command()
def demo(
    out: Path = typer.Option(Path("outputs/demo"), help="output root"),
    people: int = typer.Option(2, min=1, max=4, help="people in the scene"),
    frames: int = typer.Option(48, min=2, help="frames to render"),
    seed: int = typer.Option(0, help="scene seed"),
) -> None:
    """Render a small synthetic scene, annotate it and write the .npy, TAP-Vid pickle and overlay."""
    from .demo import DemoConfig, run_synthetic_demo
    from .synth import SceneConfig

    base = DemoConfig()
    scene = SceneConfig(**{**base.scene.model_dump(), "n_people": people, "n_frames": frames, "seed": seed})
    summary = run_synthetic_demo(out, base.model_copy(update={"scene": scene}))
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


if __name__ == "__main__":
    app()
