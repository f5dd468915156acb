"""One Prefect task per stage: decode, mesh recovery, projection, visibility, flow, filtering,
metrics, export. Each is a thin wrapper: key (:mod:`tasks.plan`) -> cache hit, or the stage's
function in :mod:`tasks.compute` -> commit. The filtering task holds two entries: the flows
sampled along the tracks (``flow_samples``), then the filter's result."""

from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE

from anthrotap.annotate import AnnotateConfig
from anthrotap.sources import VideoSource
from storage.keys import file_digest

from . import compute as stage_fn
from .plan import stage_key_for
from .refs import StageRef
from .runner import run_stage

__all__ = ["decode", "mesh_recovery", "projection", "visibility", "optical_flow", "filtering", "metrics", "export"]

_TASK = dict(cache_policy=NO_CACHE, retries=0)


def _run(cache_root, stage: str, config: AnnotateConfig, refs: dict, force: bool, streaming: bool = False,
         source: VideoSource | None = None, output_root=None) -> StageRef:
    key = stage_key_for(stage, config, {s: r.key for s, r in refs.items()}, source, output_root)
    fn = getattr(stage_fn, stage)
    extra = (source,) if stage == "decode" else (source, output_root) if stage == "export" else ()
    if streaming:
        return run_stage(cache_root, stage, key, lambda cache, out: fn(cache, out, refs, config, *extra), force, True)
    return run_stage(cache_root, stage, key, lambda cache: fn(cache, refs, config, *extra), force)


@task(name="decode", **_TASK)
def decode(cache_root: str, source: VideoSource, config: AnnotateConfig, force: bool = False) -> StageRef:
    # the root key is the content hash: what the video is, not where it lies
    return _run(cache_root, "decode", config, {}, force, streaming=True, source=source)


@task(name="mesh_recovery", **_TASK)
def mesh_recovery(cache_root: str, decoded: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    return _run(cache_root, "mesh_recovery", config, {"decode": decoded}, force)


@task(name="projection", **_TASK)
def projection(cache_root: str, meshes: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    return _run(cache_root, "projection", config, {"mesh_recovery": meshes}, force)


@task(name="visibility", **_TASK)
def visibility(cache_root: str, meshes: StageRef, projected: StageRef, config: AnnotateConfig,
               force: bool = False) -> StageRef:
    return _run(cache_root, "visibility", config, {"mesh_recovery": meshes, "projection": projected}, force)


@task(name="flow", **_TASK)
def optical_flow(cache_root: str, decoded: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    return _run(cache_root, "flow", config, {"decode": decoded}, force, streaming=True)


@task(name="filtering", **_TASK)
def filtering(cache_root: str, projected: StageRef, visible: StageRef, flows: StageRef, config: AnnotateConfig,
              force: bool = False) -> StageRef:
    # first the flows sampled along the tracks (their own entry, independent of the filter's
    # settings): a re-run with other settings reads them instead of the two dense flows
    samples = _run(cache_root, "flow_samples", config, {"projection": projected, "flow": flows}, force)
    ref = _run(cache_root, "filtering", config, {"projection": projected, "visibility": visible,
                                                 "flow_samples": samples}, force)
    return ref.model_copy(update={"seconds": ref.seconds + samples.seconds})


@task(name="metrics", **_TASK)
def metrics(cache_root: str, decoded: StageRef, meshes: StageRef, projected: StageRef, filtered: StageRef,
            config: AnnotateConfig, force: bool = False) -> StageRef:
    return _run(cache_root, "metrics", config, {"decode": decoded, "mesh_recovery": meshes, "projection": projected,
                                                "filtering": filtered}, force)


def stale_outputs(cache_root, ref: StageRef) -> list[str]:
    """Files an export entry reports that are missing or differ from the checksums it recorded."""
    from storage import open_cache

    attrs = open_cache(cache_root).open("export", ref.key).attrs
    if "remote" in attrs:  # an object-store output root: size and ETag of each uploaded object
        from storage.outputs import remote_stale

        return remote_stale(attrs["remote"])
    bad = []
    for kind, digest in attrs.get("files", {}).items():
        path = Path(attrs["outputs"][kind])
        if not path.is_file() or file_digest(path) != digest:
            bad.append(str(path))
    return bad


@task(name="export", **_TASK)
def export(cache_root: str, source: VideoSource, output_root: str, decoded: StageRef, meshes: StageRef,
           projected: StageRef, filtered: StageRef, config: AnnotateConfig, force: bool = False) -> StageRef:
    refs = {"decode": decoded, "mesh_recovery": meshes, "projection": projected, "filtering": filtered}
    ref = _run(cache_root, "export", config, refs, force, source=source, output_root=output_root)
    if ref.hit and stale_outputs(cache_root, ref):
        # a file it reports was removed or overwritten since (e.g. by a run with other settings):
        # write them again (the video and mesh overlay are kept where their sidecars still match)
        ref = _run(cache_root, "export", config, refs, True, source=source, output_root=output_root)
    return ref
