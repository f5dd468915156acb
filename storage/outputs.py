"""Output roots and inputs on an object store.

Outputs are written as everywhere else, into a local folder, then published: for a local
``output_root`` that folder is the root itself; for a URL it is this machine's mirror of the root
under the scratch folder, and each written file is uploaded to the same relative path under the
URL (after the file is complete, so the store never holds a half-written output). The export entry
records each file's SHA-256 (as for local roots) and, for a URL, the object's size and ETag as the
store reported them after the upload: a later hit checks those (one HEAD per file) instead of
downloading the videos, and a file another run overwrote since gets a new ETag and is exported
again.

Inputs given as URLs (``s3://bucket/clips/a.mp4``) are copied to the scratch folder before
decoding, keyed by URL, size and ETag (a second run on the machine reuses the copy).
"""

import hashlib
import json
import os
import uuid
from pathlib import Path

import fsspec

from .objstore import check_url, is_url, scratch_dir

__all__ = ["output_dir", "publish", "remote_stale", "local_copy", "join", "display"]


def join(root, *parts: str) -> str:
    """``root``/parts for a folder or a URL."""
    root = str(root)
    if is_url(root):
        return "/".join([check_url(root), *parts])
    return str(Path(root, *parts))


def display(root) -> str:
    """How a root is shown in summaries and artifacts: a URL as given, a folder resolved."""
    return check_url(root) if is_url(root) else str(Path(root).resolve())


def output_dir(output_root) -> Path:
    """The local folder outputs are written to: ``output_root`` itself, or for a URL this machine's
    mirror of it (``<scratch>/outputs/<digest of the URL>``)."""
    if not is_url(output_root):
        return Path(output_root)
    url = check_url(output_root)
    path = scratch_dir() / "outputs" / hashlib.sha256(url.encode()).hexdigest()[:16]
    path.mkdir(parents=True, exist_ok=True)
    return path


def _fs(url: str):
    return fsspec.url_to_fs(url)


def _state(info: dict) -> dict:
    etag = info.get("ETag") or info.get("etag") or info.get("md5") or info.get("mtime")
    return {"size": int(info.get("size") or 0), "etag": str(etag) if etag is not None else None}


def publish(output_root, local_root: Path, files: list[Path], removed: list[Path] = ()) -> dict[str, dict]:
    """Upload ``files`` (under ``local_root``) to the same paths under ``output_root`` (a URL) and
    delete the ``removed`` ones there; returns {url: {"size", "etag"}} of the uploaded objects."""
    url = check_url(output_root)
    fs, base = _fs(url)
    state = {}
    for file in files:
        rel = Path(file).relative_to(local_root).as_posix()
        remote = f"{base.rstrip('/')}/{rel}"
        fs.invalidate_cache(remote)
        try:
            info = fs.info(remote)
        except FileNotFoundError:
            info = None
        if not (info and _same_object(info, Path(file))):  # e.g. the video a filter-only re-run keeps
            fs.put_file(str(file), remote)
            fs.invalidate_cache(remote)
            info = fs.info(remote)
        state[join(url, rel)] = _state(info)
    for file in removed:
        remote = f"{base.rstrip('/')}/{Path(file).relative_to(local_root).as_posix()}"
        try:
            fs.rm(remote)
        except FileNotFoundError:
            pass
    return state


def _same_object(info: dict, local: Path) -> bool:
    """The stored object has the local file's bytes: same size and an ETag equal to its MD5 (S3's
    ETag of a single-part upload; anything else counts as different and is uploaded)."""
    etag = str(info.get("ETag") or info.get("etag") or "").strip('"')
    if int(info.get("size") or -1) != local.stat().st_size or len(etag) != 32:
        return False
    h = hashlib.md5(usedforsecurity=False)
    with open(local, "rb") as fh:
        while block := fh.read(1 << 22):
            h.update(block)
    return h.hexdigest() == etag


def remote_stale(recorded: dict[str, dict]) -> list[str]:
    """URLs whose object is missing or differs (size or ETag) from what was recorded."""
    bad = []
    for url, want in recorded.items():
        fs, path = _fs(url)
        fs.invalidate_cache(path)
        try:
            if _state(fs.info(path)) != want:
                bad.append(url)
        except FileNotFoundError:
            bad.append(url)
    return bad


def local_copy(url: str) -> Path:
    """A local copy of the object at ``url`` (reused while its size and ETag are unchanged)."""
    url = check_url(url)
    fs, path = _fs(url)
    state = _state(fs.info(path))
    folder = scratch_dir() / "inputs" / hashlib.sha256(url.encode()).hexdigest()[:16]
    folder.mkdir(parents=True, exist_ok=True)
    target, side = folder / Path(path).name, folder / (Path(path).name + ".state")
    try:
        if target.is_file() and json.loads(side.read_text()) == state:
            return target
    except (OSError, ValueError):
        pass
    tmp = folder / f".{target.name}.part-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    fs.get_file(path, str(tmp))
    os.replace(tmp, target)
    side.write_text(json.dumps(state))
    return target
