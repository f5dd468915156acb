"""What each stage's key is made of, declared in one place.

A stage key (:func:`stage_key_for`) is the SHA-256 of the canonical JSON of:

- ``config``: the stage's settings (:data:`STAGE_SETTINGS`, parts of
  :class:`~anthrotap.annotate.AnnotateConfig` by dotted path) as ``model_dump(mode="json")``,
  less the fields that cannot change its result (:data:`EXECUTION_ONLY`, and
  :data:`UNUSED_BY_BACKEND` for the backend in use); files named by a setting
  (:data:`CONTENT_KEYED`) count by content hash, not path; plus the extras a stage reads
  (decode: the source's frame rate; export: the output name and folder);
- ``code``: the fingerprint of the function that computes the stage (:data:`STAGE_CODE`), the
  ``anthrotap`` modules it imports (transitively), the versions of the libraries they import
  (:func:`storage.keys.code_fingerprint`), and the content hashes of the model files the stage
  reads (:func:`model_files`);
- ``inputs``: the keys of the stages it reads (:data:`STAGE_INPUTS`); decode's input is the
  content hash of the video, so the same bytes give the same keys anywhere.

The tasks key their results with these, and :func:`plan_keys` chains them for a source without
computing anything, which is what ``anthrotap cache gc`` keeps. ``tests/test_keys.py`` walks
every field of every stage's settings and checks that it changes that stage's key and every key
downstream, or is declared here as execution-only / unused.
"""

import functools
import hashlib
import json
from pathlib import Path

from anthrotap.annotate import AnnotateConfig
from anthrotap.export import output_stem
from anthrotap.sources import VideoSource
from anthrotap.video import content_hash
from storage.keys import code_fingerprint, file_digest, stage_key

__all__ = ["STAGE_INPUTS", "STAGE_SETTINGS", "STAGE_CODE", "EXECUTION_ONLY", "UNUSED_BY_BACKEND", "CONTENT_KEYED",
           "stage_config", "stage_code", "stage_key_for", "model_files", "plan_keys", "downstream"]

#: The stages whose keys each stage's key includes (in pipeline order).
STAGE_INPUTS = {
    "decode": (),
    "mesh_recovery": ("decode",),
    "projection": ("mesh_recovery",),
    "visibility": ("mesh_recovery", "projection"),
    "flow": ("decode",),
    # the flows sampled along the tracks: what filtering reads, so a filter re-run skips the dense flows
    "flow_samples": ("projection", "flow"),
    "filtering": ("projection", "visibility", "flow_samples"),
    "metrics": ("decode", "mesh_recovery", "projection", "filtering"),
    # not metrics: the export reads none of its figures, so the two run side by side
    "export": ("decode", "mesh_recovery", "projection", "filtering"),
}

#: The settings each stage reads: dotted paths into AnnotateConfig.
STAGE_SETTINGS = {
    "decode": ("decode",),
    "mesh_recovery": ("mesh_recovery",),
    "projection": ("tracks",),
    "visibility": ("visibility",),
    "flow": ("flow",),
    "flow_samples": (),
    "filtering": ("filtering",),
    "metrics": ("export.min_visible_frames", "export.min_training_frames"),
    "export": ("export",),
}

#: The function that computes each stage's result (module:function); its fingerprint covers the
#: module-level helpers it calls and every anthrotap module reachable by imports from them.
STAGE_CODE = {stage: f"tasks.compute:{stage}" for stage in STAGE_INPUTS}

#: Settings that cannot change any result (how, not what): never in a key.
EXECUTION_ONLY = {
    "visibility.device": "torch device of the exact backend: the same visibility on any device",
    "flow.threads": "OpenCV thread count: DIS gives the same flow with any",
}

#: Settings a backend does not read: out of the key while that backend is selected.
_NOT_FIT = ("mesh_recovery.precomputed_path", "mesh_recovery.smpl_model_path", "mesh_recovery.oracle")
_FIT_ONLY = ("mesh_recovery.detection", "mesh_recovery.tracking", "mesh_recovery.reid", "mesh_recovery.recall",
             "mesh_recovery.orientation", "mesh_recovery.silhouette", "mesh_recovery.fitting",
             "mesh_recovery.bridge_gaps")
UNUSED_BY_BACKEND = {
    ("mesh_recovery.backend", "fit"): _NOT_FIT,
    ("mesh_recovery.backend", "precomputed"): _FIT_ONLY + ("mesh_recovery.oracle",),
    ("mesh_recovery.backend", "oracle"): _FIT_ONLY + ("mesh_recovery.precomputed_path",
                                                      "mesh_recovery.smpl_model_path"),
    ("mesh_recovery.detection.multipose_model_path", None): ("mesh_recovery.detection.multipose_scale",
                                                            "mesh_recovery.detection.multipose_every",
                                                            "mesh_recovery.detection.multipose_min_score"),
    ("visibility.backend", "embree"): ("visibility.device",),
    ("flow.backend", "dis"): ("flow.precomputed_path", "flow.raft_weights", "flow.raft_iterations", "flow.raft_device"),
    ("flow.backend", "precomputed"): ("flow.preset", "flow.raft_weights", "flow.raft_iterations", "flow.raft_device"),
    ("flow.backend", "raft"): ("flow.preset", "flow.precomputed_path"),
}

#: Settings naming a file that the stage reads: keyed by the file's content hash, not its path.
CONTENT_KEYED = ("mesh_recovery.precomputed_path", "mesh_recovery.smpl_model_path", "flow.precomputed_path",
                 "flow.raft_weights", "mesh_recovery.detection.landmark_model_path",
                 "mesh_recovery.detection.multipose_model_path")

#: Stages that pose meshes with the Anny body model (its model file is part of their code).
_POSES_ANNY = ("mesh_recovery", "projection", "visibility", "export")


def _get(model, dotted: str):
    for part in dotted.split("."):
        model = getattr(model, part)
    return model


def _drop(tree: dict, dotted: str) -> None:
    *parents, leaf = dotted.split(".")
    for part in parents:
        tree = tree.get(part, {})
    tree.pop(leaf, None)


def _selected(config: AnnotateConfig) -> dict:
    """The settings of every stage as one JSON tree, execution-only and unused fields removed,
    content-keyed paths replaced by their content hash."""
    tree = config.model_dump(mode="json")
    for dotted in EXECUTION_ONLY:
        _drop(tree, dotted)
    for (field, value), unused in UNUSED_BY_BACKEND.items():
        if _get(config, field) == value:
            for dotted in unused:
                _drop(tree, dotted)
    for dotted in CONTENT_KEYED:
        path = _get(config, dotted)
        stage, *rest = dotted.split(".")
        node = tree[stage]
        for part in rest[:-1]:
            node = node.get(part, {})  # a parent removed as unused by the backend: nothing to key
        if rest[-1] in node:
            node[rest[-1]] = None if path is None else {"sha256": _content(path, dotted)}
    return tree


def _content(path, setting: str) -> str:
    """SHA-256 of the file a setting names; of a folder (precomputed flow as .flo files), of
    its files' names and digests."""
    from anthrotap.errors import InputError

    path = Path(path)
    if path.is_dir() and setting == "flow.precomputed_path":
        from anthrotap.flow.precomputed import precomputed_digest_files

        listing = [(f.name, file_digest(f)) for f in precomputed_digest_files(path)]
        return hashlib.sha256(json.dumps(listing).encode()).hexdigest()
    if not path.is_file():
        raise InputError(f"{path}: the file named by setting {setting} does not exist")
    if setting == "mesh_recovery.detection.multipose_model_path":  # a TF.js model.json: its weight files count too
        from anthrotap.mesh.tfjs_graph import weight_files

        listing = [file_digest(path)] + [(f.name, file_digest(f)) for f in weight_files(path)]  # not the json's name
        return hashlib.sha256(json.dumps(listing).encode()).hexdigest()
    return file_digest(path)


def stage_config(stage: str, config: AnnotateConfig, source: VideoSource | None = None, output_root=None) -> dict:
    """The settings a stage's key holds (JSON), with its extras."""
    tree = _selected(config)
    out = {}
    for dotted in STAGE_SETTINGS[stage]:
        node = tree
        for part in dotted.split("."):
            node = node[part]
        out[dotted] = node
    if stage == "decode":
        out["source_fps"] = source.fps if source else None
    if stage == "export":
        out["output_name"] = output_stem(source.name)
        from storage.outputs import display

        out["output_root"] = display(output_root)  # a folder resolved, a URL as given (no credentials)
    return out


def model_files(stage: str, config: AnnotateConfig) -> dict[str, str]:
    """{name: path} of the model files a stage reads (their content hashes go in its key)."""
    files = {}
    if stage in _POSES_ANNY:
        from anthrotap.body import model_files as anny_files

        files.update({f"anny/{p.name}": str(p) for p in anny_files()})
    if stage == "mesh_recovery" and config.mesh_recovery.backend == "fit":
        from anthrotap.mesh.pose_bundle import default_bundle_path

        files["pose_bundle"] = str(default_bundle_path())
        if config.mesh_recovery.detection.runtime == "litert":  # the wheel's tflite files, read directly
            from anthrotap.mesh.blazepose import model_files as blazepose_files

            files.update({f"blazepose/{p.name}": str(p)
                          for p in blazepose_files(config.mesh_recovery.detection.landmark_model_path)})
    return files


@functools.lru_cache(maxsize=None)
def _code(stage: str) -> dict:
    module, function = STAGE_CODE[stage].split(":")
    return code_fingerprint(module, function, ("anthrotap",))


def stage_code(stage: str, config: AnnotateConfig) -> dict:
    """The code part of a stage's key: source fingerprint, library versions, model file hashes."""
    fp = _code(stage)
    models = {}
    for name, path in model_files(stage, config).items():
        if not Path(path).is_file():
            from anthrotap.errors import InputError

            raise InputError(f"{path}: model file of stage {stage} is missing (run scripts/setup.sh)")
        models[name] = file_digest(path)
    return {"digest": fp["digest"], "libraries": fp["libraries"], "models": models}


def downstream(stage: str) -> list[str]:
    """Stages whose keys include ``stage``'s, directly or not."""
    out: list[str] = []
    for s, inputs in STAGE_INPUTS.items():
        if any(i == stage or i in out for i in inputs):
            out.append(s)
    return out


def stage_key_for(stage: str, config: AnnotateConfig, input_keys: dict[str, str], source: VideoSource | None = None,
                  output_root=None) -> str:
    """The key of ``stage`` given the keys of its input stages (and, for decode, the source)."""
    if stage == "decode":
        inputs = {"content": content_hash(source.decode_input)}
    else:
        inputs = {name: input_keys[name] for name in STAGE_INPUTS[stage]}
    return stage_key(stage, stage_code(stage, config), stage_config(stage, config, source, output_root), inputs)


def localized(source: VideoSource) -> VideoSource:
    """The source with a URL input (``s3://...``) replaced by its local copy (same name)."""
    if source.path and "://" in source.path and not source.frames:
        from storage.outputs import local_copy

        return VideoSource(name=source.name, path=str(local_copy(source.path)), fps=source.fps)
    return source


def plan_keys(source: VideoSource, config: AnnotateConfig, output_root) -> dict[str, str]:
    """Every stage's key for one source (nothing is computed or read but content hashes)."""
    keys: dict[str, str] = {}
    source = localized(source)
    for stage in STAGE_INPUTS:
        keys[stage] = stage_key_for(stage, config, keys, source, output_root)
    return keys
