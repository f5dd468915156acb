"""Cache keys hold everything that can change a stage's result and nothing that cannot.

Walks every field of every stage's settings under six bases (each must change its stage's key and every key
downstream, or be declared execution-only / unused in tasks/plan.py), and checks that code,
library versions and model files are in the keys that depend on them.
"""

import json
import shutil
import sys
import textwrap
import typing
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel

from anthrotap.annotate import AnnotateConfig
from anthrotap.sources import VideoSource
from storage.keys import canonical_json, code_fingerprint
from tasks import plan


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    video = tmp_path_factory.mktemp("video") / "v.mp4"
    video.write_bytes(b"not decoded: keys only hash the bytes" * 10)
    return VideoSource(name="cat/v", path=str(video))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("files")
    for name in ("a.npz", "b.npz", "a_copy.npz"):
        (d / name).write_bytes(b"A" * 64 if name != "b.npz" else b"B" * 64)
    return d


def _leaves(model: BaseModel, prefix: str = ""):
    """(dotted path, field info, value) of every non-model field, recursively."""
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        path = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            yield from _leaves(value, path + ".")
        else:
            yield path, info, value


def _candidates(info, value, files: Path):
    """Other valid-looking values of a field (validated by the caller)."""
    ann = info.annotation
    args = typing.get_args(ann)
    if info.examples:  # a field that says what a valid other value looks like (e.g. names from a table)
        return [v for v in info.examples if v != value]
    if typing.get_origin(ann) is typing.Literal:
        return [v for v in args if v != value]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value - 1, value * 2]
    if isinstance(value, float):
        return [value * 1.1 + 0.01, value * 0.9, value + 1.0]
    if isinstance(value, tuple):
        return [tuple(type(v)(v + 1) for v in value), tuple(type(v)(v * 1.1 + 0.01) for v in value)]
    if value is None:
        if Path in args or any(typing.get_origin(a) is None and a is Path for a in args):
            return [files / "a.npz"]
        if int in args:
            return [100]
        if float in args:
            return [1.5]
    if isinstance(value, Path):
        return [files / "b.npz"]
    if isinstance(value, str):
        return ["cuda:0", value + "x"]
    raise AssertionError(f"no alternative value for a field of type {ann}")


def _with(config: AnnotateConfig, dotted: str, value) -> AnnotateConfig | None:
    tree = config.model_dump()
    node = tree
    *parents, leaf = dotted.split(".")
    for part in parents:
        node = node[part]
    node[leaf] = value
    try:
        return AnnotateConfig.model_validate(tree)
    except Exception:
        return None


def _owner(dotted: str) -> list[str]:
    """Stages whose settings include the field."""
    return [s for s, parts in plan.STAGE_SETTINGS.items() if any(dotted == p or dotted.startswith(p + ".")
                                                                 for p in parts)]


def _excluded(config: AnnotateConfig, dotted: str) -> bool:
    if dotted in plan.EXECUTION_ONLY:
        return True
    for (field, choice), unused in plan.UNUSED_BY_BACKEND.items():
        if plan._get(config, field) == choice and any(dotted == u or dotted.startswith(u + ".") for u in unused):
            return True
    return False


BASES = {
    "fit": AnnotateConfig(),
    "precomputed": AnnotateConfig(mesh_recovery={"backend": "precomputed"}),
    "oracle": AnnotateConfig(mesh_recovery={"backend": "oracle"}),
    "torch visibility": AnnotateConfig(visibility={"backend": "torch"}),
    "precomputed flow": AnnotateConfig(flow={"backend": "precomputed"}),
    "raft flow": AnnotateConfig(flow={"backend": "raft"}),
}


@pytest.mark.parametrize("base", BASES)
def test_every_setting_changes_its_keys_or_is_declared(base, source, tmp_path, files):
    config = BASES[base]
    out = tmp_path / "out"
    ref = plan.plan_keys(source, config, out)
    walked = 0
    for dotted, info, value in _leaves(config):
        owners = _owner(dotted)
        assert owners, f"{dotted}: no stage's settings include it (tasks/plan.py STAGE_SETTINGS)"
        changed = [c for c in (_with(config, dotted, v) for v in _candidates(info, value, files)) if c is not None]
        assert changed, f"{dotted}: no valid other value found"
        keys = plan.plan_keys(source, changed[0], out)
        if _excluded(config, dotted):
            assert keys == ref, f"{dotted} is declared execution-only/unused but changes keys under {base}"
            continue
        walked += 1
        for stage in owners:
            for s in [stage] + plan.downstream(stage):
                assert keys[s] != ref[s], f"{dotted} ({base}): key of {s} did not change"
        untouched = set(plan.STAGE_INPUTS) - set(owners) - {d for o in owners for d in plan.downstream(o)}
        for s in untouched:
            assert keys[s] == ref[s], f"{dotted} ({base}): key of {s} changed although it does not read it"
    assert walked > 20


def test_output_name_root_and_frame_rate_are_in_the_keys(source, tmp_path):
    config = AnnotateConfig()
    ref = plan.plan_keys(source, config, tmp_path / "out")
    copy = VideoSource(name="cat/copy_of_v", path=source.path)  # same bytes, another name
    keys = plan.plan_keys(copy, config, tmp_path / "out")
    assert keys["decode"] == ref["decode"] and keys["metrics"] == ref["metrics"]
    assert keys["export"] != ref["export"]
    assert plan.plan_keys(source, config, tmp_path / "elsewhere")["export"] != ref["export"]
    slow = VideoSource(name="cat/v", frames=[source.path], fps=10.0)
    fast = VideoSource(name="cat/v", frames=[source.path], fps=30.0)
    a, b = plan.plan_keys(slow, config, tmp_path / "out"), plan.plan_keys(fast, config, tmp_path / "out")
    assert all(a[s] != b[s] for s in plan.STAGE_INPUTS)


def test_content_keyed_files_count_by_content_not_path(source, tmp_path, files):
    def keys(precomputed, smpl):
        cfg = AnnotateConfig(mesh_recovery={"backend": "precomputed", "precomputed_path": precomputed,
                                            "smpl_model_path": smpl})
        return plan.plan_keys(source, cfg, tmp_path / "out")

    ref = keys(files / "a.npz", files / "a.npz")
    assert keys(files / "a_copy.npz", files / "a_copy.npz") == ref  # same bytes elsewhere: same results
    swapped = tmp_path / "smpl.npz"
    shutil.copy(files / "a.npz", swapped)
    before = keys(files / "a.npz", swapped)
    assert before == ref
    swapped.write_bytes(b"B" * 64)  # swap the model file, keep its path
    after = keys(files / "a.npz", swapped)
    assert after["mesh_recovery"] != before["mesh_recovery"] and after["export"] != before["export"]
    assert after["decode"] == before["decode"] and after["flow"] == before["flow"]
    from anthrotap.errors import InputError

    with pytest.raises(InputError, match="smpl_model_path"):
        keys(files / "a.npz", tmp_path / "missing.npz")


def test_model_files_are_keyed_by_content(source, tmp_path, monkeypatch):
    from anthrotap.mesh.pose_bundle import default_bundle_path

    ref = plan.plan_keys(source, AnnotateConfig(), tmp_path)
    bundle = tmp_path / "bundle.task"
    shutil.copy(default_bundle_path(), bundle)
    monkeypatch.setenv("ANTHROTAP_POSE_BUNDLE", str(bundle))
    assert plan.plan_keys(source, AnnotateConfig(), tmp_path) == ref  # same bytes
    with open(bundle, "ab") as fh:
        fh.write(b"\0")
    changed = plan.plan_keys(source, AnnotateConfig(), tmp_path)
    assert changed["mesh_recovery"] != ref["mesh_recovery"] and changed["flow"] == ref["flow"]
    anny = plan.stage_code("projection", AnnotateConfig())["models"]
    assert anny and all(k.startswith("anny/") for k in anny)


def test_library_versions_that_shape_numbers_are_in_the_keys():
    import importlib.metadata as md

    libs = {s: plan.stage_code(s, AnnotateConfig())["libraries"] for s in plan.STAGE_INPUTS}
    assert libs["decode"]["opencv-python-headless"] == md.version("opencv-python-headless")
    assert "opencv-python-headless" in libs["flow"]
    for dist in ("mediapipe", "torch", "anny", "warp-lang", "numpy"):
        assert libs["mesh_recovery"][dist] == md.version(dist)
    assert libs["visibility"]["embreex"] == md.version("embreex")
    # flow reaches torch through its RAFT backend (conservative: a torch upgrade re-runs DIS flow too)
    assert "torch" in libs["flow"] and "mediapipe" not in libs["flow"] and "mediapipe" not in libs["filtering"]
    for stage_libs in libs.values():
        assert not set(stage_libs) & {"pydantic", "prefect", "typer", "zarr"}


def _write_package(root: Path, name: str, files: dict[str, str]) -> None:
    pkg = root / name
    pkg.mkdir(exist_ok=True)
    for rel, text in files.items():
        (pkg / rel).write_text(textwrap.dedent(text))


def test_code_fingerprint_follows_imports_and_ignores_docs(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    _write_package(tmp_path, "fpkg", {
        "__init__.py": "",
        "deep.py": "def f(x):\n    return x + 1\n",
        "mid.py": "from .deep import f\n\ndef g(x):\n    return f(x) * 2\n",
        "lazy.py": "def h():\n    from fpkg.deep import f\n    return f\n",
        "other.py": "def unrelated():\n    return 0\n",
        "dotted.py": "def k():\n    return 3\n",
        "stage.py": '''
            import numpy as np
            import fpkg.dotted
            from fpkg.mid import g
            from fpkg.other import unrelated
            from fpkg import lazy

            def _helper(x):
                return g(x)

            def compute(x: "unrelated"):
                return np.asarray(_helper(x)) + lazy.h()(0) + fpkg.dotted.k()
            ''',
    })

    def fp():
        from storage import keys

        keys._fingerprint.cache_clear()
        keys._parsed.cache_clear()
        keys._module_file.cache_clear()
        return code_fingerprint("fpkg.stage", "compute", ("fpkg",))

    ref = fp()
    assert {"fpkg.mid", "fpkg.deep", "fpkg.lazy", "fpkg.dotted"} <= set(ref["modules"])
    assert "fpkg.other" not in ref["modules"]
    assert "numpy" in ref["libraries"]
    deep = tmp_path / "fpkg" / "deep.py"
    deep.write_text('"""Docs."""\n\n# a comment\ndef f(x):\n    """More docs."""\n    return x + 1  # same code\n')
    assert fp()["digest"] == ref["digest"]  # documentation and formatting only
    deep.write_text("def f(x):\n    return x + 2\n")  # two imports away from the stage function
    assert fp()["digest"] != ref["digest"]
    deep.write_text("def f(x):\n    return x + 1\n")
    (tmp_path / "fpkg" / "other.py").write_text("def unrelated():\n    return 1\n")
    assert fp()["digest"] == ref["digest"]  # not used by the stage
    stage = tmp_path / "fpkg" / "stage.py"
    stage.write_text(stage.read_text().replace("return g(x)", "return g(x) + 0"))
    assert fp()["digest"] != ref["digest"]  # a helper of the stage function
    stage.write_text(stage.read_text().replace("return g(x) + 0", "return g(x)"))
    assert fp()["digest"] == ref["digest"]
    (tmp_path / "fpkg" / "dotted.py").write_text("def k():\n    return 4\n")
    assert fp()["digest"] != ref["digest"]  # reached through ``import fpkg.dotted``


def test_stage_code_covers_the_modules_each_stage_calls():
    mods = {s: set(plan._code(s)["modules"]) for s in plan.STAGE_INPUTS}
    assert {"anthrotap.video"} <= mods["decode"]
    assert {"anthrotap.mesh.recover", "anthrotap.mesh.fit", "anthrotap.mesh.detect", "anthrotap.mesh.track"} \
        <= mods["mesh_recovery"]
    assert {"anthrotap.pipeline", "anthrotap.camera", "anthrotap.body"} <= mods["projection"]
    assert {"anthrotap.embree_occlusion", "anthrotap.visibility"} <= mods["visibility"]
    assert {"anthrotap.flow"} <= mods["flow"] and "anthrotap.mesh.fit" not in mods["flow"]
    assert {"anthrotap.filtering", "anthrotap.sampling"} <= mods["filtering"]
    assert {"anthrotap.metrics"} <= mods["metrics"]
    assert {"anthrotap.export"} <= mods["export"]
    assert "anthrotap.annotate" not in set().union(*mods.values())  # a signature's type pulls nothing in


def test_canonical_json_serialises_nested_models_by_their_fields():
    from anthrotap.video import DecodeConfig

    text = canonical_json({"decode": DecodeConfig(max_side=640), "fps": None, "p": Path("/x")})
    assert json.loads(text) == {"decode": {"max_frames": None, "max_side": 640, "folder_fps": 30.0}, "fps": None,
                                "p": "/x"}
    assert canonical_json({"b": 1, "a": [np.float32(0.5), (1, 2)]}) == '{"a":[0.5,[1,2]],"b":1}'
    with pytest.raises(TypeError, match="canonical JSON"):
        canonical_json({"x": object()})
    with pytest.raises(TypeError):
        canonical_json({"x": np.zeros(3)})


def test_fingerprints_computed_from_many_threads_equal_the_sequential_ones():
    """Stage keys are computed in task threads side by side (flow beside mesh recovery)."""
    import threading

    from storage import keys

    stages = list(plan.STAGE_CODE)
    sequential = {s: code_fingerprint(*plan.STAGE_CODE[s].split(":"), ("anthrotap",))["digest"] for s in stages}
    keys._fingerprint.cache_clear()
    keys._parsed.cache_clear()
    got, errors = {}, []

    def run(stage):
        try:
            got[stage] = code_fingerprint(*plan.STAGE_CODE[stage].split(":"), ("anthrotap",))["digest"]
        except Exception as exc:
            errors.append(repr(exc))

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)
    try:
        threads = [threading.Thread(target=run, args=(s,)) for s in stages]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(old)
    assert errors == [] and got == sequential
