"""What each stage's key is made of (its config and its inputs), in one place.

The tasks use these to key their results, and :func:`plan_keys` chains them for a source without
computing anything, which is what ``anthrotap cache gc`` keeps.
"""

from pathlib import Path

from anthrotap.annotate import AnnotateConfig
from anthrotap.sources import VideoSource
from anthrotap.video import content_hash
from storage import stage_key

from .refs import STAGE_VERSIONS

__all__ = ["stage_config", "stage_inputs", "plan_keys", "STAGE_INPUTS"]

#: The stages whose keys each stage's key includes.
STAGE_INPUTS = {
    "decode": (),
    "mesh_recovery": ("decode",),
    "projection": ("mesh_recovery",),
    "visibility": ("mesh_recovery", "projection"),
    "flow": ("decode",),
    "filtering": ("projection", "visibility", "flow"),
    "metrics": ("decode", "mesh_recovery", "projection", "filtering"),
    "export": ("decode", "mesh_recovery", "projection", "filtering", "metrics"),
}


def stage_config(stage: str, config: AnnotateConfig, source: VideoSource | None = None, output_root=None):
    """The part of the configuration a stage's key depends on."""
    if stage == "decode":
        return {"decode": config.decode, "fps": source.fps if source else None}
    if stage == "mesh_recovery":
        return config.mesh_recovery
    if stage == "projection":
        return config.tracks
    if stage == "visibility":
        return config.visibility
    if stage == "flow":
        return config.flow
    if stage == "filtering":
        return config.filtering
    if stage == "metrics":
        return {}
    if stage == "export":
        return {"export": config.export, "output_root": str(Path(output_root).resolve())}
    raise KeyError(stage)


def stage_inputs(stage: str, keys: dict[str, str], config: AnnotateConfig, source: VideoSource) -> dict[str, str]:
    """Input keys of a stage given the keys of the stages before it (and the content hashes)."""
    if stage == "decode":
        return {"content": content_hash(source.decode_input)}
    inputs = {name: keys[name] for name in STAGE_INPUTS[stage]}
    rec = config.mesh_recovery
    if stage == "mesh_recovery" and rec.backend == "precomputed" and rec.precomputed_path is not None:
        inputs["precomputed"] = content_hash(rec.precomputed_path)
    return inputs


def plan_keys(source: VideoSource, config: AnnotateConfig, output_root) -> dict[str, str]:
    """Every stage's key for one source (nothing is computed or read but content hashes)."""
    keys: dict[str, str] = {}
    for stage in STAGE_INPUTS:
        keys[stage] = stage_key(stage, STAGE_VERSIONS[stage], stage_config(stage, config, source, output_root),
                                stage_inputs(stage, keys, config, source))
    return keys
