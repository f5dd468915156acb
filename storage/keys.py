"""What a cache key is made of: canonical JSON, fingerprints of code, libraries and files.

A key is the SHA-256 of the canonical JSON of everything that can change a stage's bytes
(:func:`stage_key`). This module knows nothing of the stages themselves; ``tasks/plan.py``
declares, per stage, which settings, input keys, functions and model files go in.

- :func:`canonical_json`: sorted keys, no spaces, pydantic models by ``model_dump(mode="json")``
  at any depth, paths as strings; anything else that JSON cannot hold is an error (never a
  ``str()`` whose format could change under the key).
- :func:`code_fingerprint`: the source of one function (and the module-level helpers it calls),
  plus every module of the named packages that it imports, transitively (module-level and
  function-level imports alike). Sources are compared as syntax trees without docstrings, so
  comments, formatting and documentation do not change keys; any change of code does.
- :func:`library_versions`: versions of the third-party distributions that the same code
  imports, and what they require in turn (installed ones), less :data:`NOT_NUMERIC`.
- :func:`file_digest`: SHA-256 of a file's content (memoised on path, size and mtime).
"""

import ast
import functools
import hashlib
import importlib.metadata as metadata
import importlib.util
import json
import re
import sys
import threading
from pathlib import Path, PurePath

__all__ = ["canonical_json", "stage_key", "code_fingerprint", "file_digest", "library_versions", "NOT_NUMERIC"]

#: Distributions imported by stage code (or required by those) that cannot change a number it
#: computes (validation, typing, command line, orchestration, downloads, file formats read
#: losslessly, plotting): their versions stay out of keys.
NOT_NUMERIC = frozenset({"pydantic", "pydantic-core", "typing-extensions", "annotated-types", "typing-inspection",
                         "typer", "click", "rich", "prefect", "filelock", "jinja2", "markupsafe", "fsspec",
                         "setuptools", "packaging", "absl-py", "attrs", "protobuf", "flatbuffers", "sympy",
                         "mpmath", "networkx", "pyyaml", "tqdm", "platformdirs", "colorama", "requests",
                         "certifi", "urllib3", "idna", "charset-normalizer", "safetensors", "pillow", "matplotlib",
                         "contourpy", "cycler", "fonttools", "kiwisolver", "pyparsing", "python-dateutil", "six"})


def _jsonable(value):
    if hasattr(value, "model_dump"):
        return _jsonable(value.model_dump(mode="json"))
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, PurePath):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if hasattr(value, "item") and getattr(value, "shape", None) == ():  # numpy scalar
        return value.item()
    raise TypeError(f"canonical_json: {type(value).__name__} has no canonical JSON form ({value!r:.80})")


def canonical_json(value) -> str:
    """Canonical JSON: sorted keys, no spaces; pydantic models (at any depth) by their JSON dump."""
    return json.dumps(_jsonable(value), sort_keys=True, separators=(",", ":"), allow_nan=True)


def stage_key(stage: str, code, config, inputs: dict[str, str] | list[str]) -> str:
    """Hex SHA-256 of the stage name, its code fingerprint (any JSON-able value), the canonical
    config JSON and the input keys."""
    payload = canonical_json({"stage": stage, "code": code, "config": config, "inputs": inputs})
    return hashlib.sha256(payload.encode()).hexdigest()


_DIGESTS: dict[tuple, str] = {}


def file_digest(path) -> str:
    """Hex SHA-256 of a file's bytes (streamed; memoised while its size and mtime are unchanged)."""
    path = Path(path)
    st = path.stat()
    memo = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if memo not in _DIGESTS:
        h = hashlib.sha256()
        with open(path, "rb") as fh:
            while block := fh.read(1 << 22):
                h.update(block)
        _DIGESTS[memo] = h.hexdigest()
    return _DIGESTS[memo]


# ---------------------------------------------------------------- code fingerprints


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


@functools.lru_cache(maxsize=None)
def _parsed(path: str) -> ast.Module:
    return ast.parse(Path(path).read_text(), filename=path)


def _normalised(node: ast.AST) -> str:
    """A syntax tree as text without docstrings, comments, formatting or line numbers."""
    return ast.dump(_strip_docstrings(ast.parse(ast.unparse(node))), include_attributes=False)


@functools.lru_cache(maxsize=None)
def _module_file(name: str) -> str | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    return spec.origin if spec and spec.origin and spec.origin.endswith(".py") else None


def _resolve(module: str, node: ast.ImportFrom | ast.Import) -> list[str]:
    """Absolute module names an import statement inside ``module`` may load (with attributes that
    could be submodules)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        package = module.split(".")
        is_package = (_module_file(module) or "").endswith("__init__.py")
        parent = package if is_package else package[:-1]
        parent = parent[: len(parent) - (node.level - 1)]
        base = ".".join(parent + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def _imports(module: str, tree: ast.AST) -> set[str]:
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.update(_resolve(module, node))
    return found


def _with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def code_fingerprint(module: str, function: str, packages: tuple[str, ...]) -> dict:
    """Fingerprint of ``module.function``: its source and the module-level helpers it uses, the
    modules of ``packages`` that these import (transitively, with their parent packages), and the
    versions of the third-party distributions they import:
    ``{"digest": hex, "modules": [names], "libraries": {distribution: version}}``.

    Only the function body counts (not its decorators or annotations), so a type named in a
    signature does not pull its module in.
    """
    with _AST_LOCK:
        return dict(_fingerprint(module, function, tuple(packages)))


#: CPython 3.11's ast module keeps a recursion counter in interpreter-wide state; two threads
#: converting syntax trees at once can trip "AST constructor recursion depth mismatch" (seen
#: when flow and mesh recovery computed their keys side by side). Fingerprints are computed
#: once per process, so they are simply computed one at a time.
_AST_LOCK = threading.RLock()


@functools.lru_cache(maxsize=None)
def _fingerprint(module: str, function: str, packages: tuple[str, ...]) -> dict:
    path = _module_file(module)
    if path is None:
        raise ImportError(f"code_fingerprint: no Python source for module {module!r}")
    tree = _parsed(path)
    top = {n.name: n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}
    imported: dict[str, set[str]] = {}  # local name -> modules (or module.attr) it stands for
    for node in tree.body:
        if isinstance(node, ast.Import):  # ``import a.b`` binds ``a`` and loads ``a.b``
            for a in node.names:
                imported.setdefault(a.asname or a.name.split(".")[0], set()).add(a.name)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, node)[0]
            for a in node.names:
                imported.setdefault(a.asname or a.name, set()).add(f"{base}.{a.name}")
    if function not in top:
        raise KeyError(f"code_fingerprint: {module} has no top-level {function!r}")
    # the function and the module-level helpers it reaches
    parts, roots, todo, seen = [], set(), [function], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        node = top[name]
        body = node.body if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) else [node]
        parts.append((name, "".join(_normalised(b) for b in body)))
        for sub in body:
            for n in ast.walk(sub):
                if isinstance(n, ast.Name):
                    if n.id in top and n.id not in seen:
                        todo.append(n.id)
                    elif n.id in imported:
                        roots.update(imported[n.id])
                elif isinstance(n, (ast.Import, ast.ImportFrom)):
                    roots.update(_resolve(module, n))
    # modules of the project's packages, transitively; third-party top-level names on the way
    mods, third_party, todo = {}, set(), sorted(roots)
    while todo:
        name = todo.pop()
        top_name = name.split(".")[0]
        if top_name not in packages:
            if top_name and top_name not in sys.stdlib_module_names:
                third_party.add(top_name)
            continue
        for candidate in _with_parents(name):
            if candidate in mods:
                continue
            file = _module_file(candidate)
            if file is None:  # an attribute, not a module
                continue
            mods[candidate] = hashlib.sha256(_normalised(_parsed(file)).encode()).hexdigest()
            todo.extend(_imports(candidate, _parsed(file)))
    digest = hashlib.sha256(json.dumps({"function": sorted(parts), "modules": sorted(mods.items())}).encode())
    return {"digest": digest.hexdigest(), "modules": sorted(mods),
            "libraries": library_versions(third_party, exclude_providers=packages)}


# ---------------------------------------------------------------- library versions


@functools.lru_cache(maxsize=1)
def _distributions_of_modules() -> dict[str, list[str]]:
    return metadata.packages_distributions()


def _canonical(dist: str) -> str:
    return re.sub(r"[-_.]+", "-", dist).lower()


@functools.lru_cache(maxsize=None)
def _requirements(dist: str) -> tuple[str, ...]:
    try:
        reqs = metadata.requires(dist) or []
    except metadata.PackageNotFoundError:
        return ()
    names = []
    for req in reqs:
        if "extra ==" in req:
            continue
        m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req)
        if m:
            names.append(_canonical(m.group(1)))
    return tuple(names)


def library_versions(top_level_modules, exclude_providers=()) -> dict[str, str]:
    """{distribution: version} for the distributions providing ``top_level_modules`` and, in
    turn, the installed distributions they require, less :data:`NOT_NUMERIC` and the
    distributions providing ``exclude_providers`` (the project's own, whose code is
    fingerprinted by source instead)."""
    mapping = _distributions_of_modules()
    own = {_canonical(d) for m in exclude_providers for d in mapping.get(m, [])}
    todo = [_canonical(d) for m in top_level_modules for d in mapping.get(m, [])]
    versions: dict[str, str] = {}
    while todo:
        dist = todo.pop()
        if dist in versions or dist in NOT_NUMERIC or dist in own:
            continue
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:  # declared but not installed (e.g. mediapipe's jax)
            continue
        todo.extend(_requirements(dist))
    return dict(sorted(versions.items()))
