"""The stage cache on an object store (``s3://bucket/prefix`` or any fsspec URL).

Object stores have no atomic rename, so the local cache's protocol (build in staging, rename into
place) becomes "immutable data first, completion marker last":

``<root>/entries/<stage>/<key>/data-<writer>.zarr/``
    the entry's Zarr v3 group as one writer uploaded it; never modified after upload.
``<root>/entries/<stage>/<key>/marker.json``
    written last, in one PUT; names the writer, the data folder it committed, and the SHA-256 and
    size of every file in it. Readers trust only an entry whose marker exists and parses, and read
    only the data folder it names, so a reader never sees a mix of two writers.
``<root>/staging/<writer>.json``
    a writer's intent (which data folder it is uploading), removed after its commit. A writer
    killed mid-upload leaves the intent and a partial data folder that no marker names: invisible
    to readers, removed by :meth:`ObjectStageCache.clean_staging` once its process is gone (same
    host) or the intent is older than the limit (other hosts).

Two writers racing on one key: the marker is created with a conditional PUT (``If-None-Match: *``
on S3; exclusive create on a local fsspec file system); the loser's PUT is refused, it deletes its
own data folder (no marker ever named it) and uses the winner's entry. On a store without
conditional writes the marker is written only if absent and read back ("verified marker"); if two
writers still overlap, the later marker wins, and both data folders are complete, so readers see
one whole entry either way; the loser's folder is left to :meth:`gc`. A forced write
(``replace=True``) overwrites the marker; the data folder it replaced stays for readers that
already opened it and is removed when this process has ended (a ``retired-`` intent).

Reads go through :class:`_CommittedStore`: Zarr treats a missing chunk as fill value, so a chunk
that the marker lists but the store no longer has (deleted, or a store that lost data in a
restart) raises :class:`EntryVanished` instead of reading as zeros; chunks the marker does not
list are never requested. Verification on a hit compares the store's listing (names and sizes)
with the marker: one LIST request; ``full`` downloads and hashes every file.

Entries are built in a local staging folder (``ANTHROTAP_SCRATCH``, default the temp folder), so
checksums are computed before upload without reading anything back. The store's listing of the
uploaded folder is checked before the marker and once more after it (a store that restarted empty
in between would hold a marker naming nothing: the writer withdraws it and raises
:class:`StoreUnavailable`). Store errors of the
connection kind are retried for ``ANTHROTAP_STORE_RETRY_S`` seconds (default 30), then raise
:class:`StoreUnavailable`, which names the store and says that nothing of the entry was
committed. Endpoint and credentials come from the usual places (``AWS_ENDPOINT_URL``,
``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``, ``~/.aws``, fsspec's config), never from the URL:
a URL with credentials in it is refused, so they cannot reach keys or logs.
"""

import errno
import hashlib
import json
import os
import shutil
import tempfile
import time
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator
from urllib.parse import urlsplit

import fsspec
import zarr
from zarr.storage import FsspecStore

from anthrotap._process import process_alive

from .cache import (_HOST, CacheEntry, CacheFull, CorruptEntry, EntryChecks, EntryWriter, _failpoint,
                    _file_checksums, _staging_owner)
from .keys import canonical_json

__all__ = ["ObjectStageCache", "EntryVanished", "StoreUnavailable", "is_url", "scratch_dir", "check_url",
           "RETRY_ENV", "SCRATCH_ENV"]

SCRATCH_ENV = "ANTHROTAP_SCRATCH"
RETRY_ENV = "ANTHROTAP_STORE_RETRY_S"
_MARKER = "marker.json"
_UPLOAD_BATCH = 32  # files per concurrent upload batch (s3fs runs each batch's PUTs at once)
#: Stages whose entries are kept as a local read-through copy (``<scratch>/readthrough``): the
#: decoded frames are read by mesh recovery (several passes), flow, metrics and export, and flows by
#: every filter re-run; measured by bench/scale.py (docs/scale.md).
READ_THROUGH = frozenset({"decode", "flow"})
READ_THROUGH_ENV = "ANTHROTAP_READTHROUGH_MB"  # size limit of the local copies (default 4096 MB)
_KEEP_RECENT_S = 3600.0  # a copy opened within this is never evicted (a reader may be inside it)


def is_url(root) -> bool:
    """True for an fsspec URL other than a plain local path (``s3://``, ``gs://``, ``memory://``...)."""
    scheme = urlsplit(str(root)).scheme
    return len(scheme) > 1 and scheme != "file"  # one letter: a Windows drive


def check_url(root: str) -> str:
    """``root`` without a trailing slash; refuses credentials in the URL (they would end up in logs,
    summaries and the export key)."""
    parts = urlsplit(str(root))
    if parts.username or parts.password:
        raise ValueError(f"{parts.scheme}://...@{parts.hostname}: credentials in the store URL are refused; "
                         f"set them in the environment (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY) or ~/.aws")
    return str(root).rstrip("/")


def scratch_dir() -> Path:
    """This machine's scratch folder (staging of entries, local copies of remote inputs/outputs)."""
    path = Path(os.environ.get(SCRATCH_ENV) or Path(tempfile.gettempdir()) / f"anthrotap-scratch-{os.getuid()}")
    path.mkdir(parents=True, exist_ok=True)
    return path


class StoreUnavailable(OSError):
    """The object store could not be reached (after retries); nothing of the entry being written was
    committed, and committed entries are untouched."""


class EntryVanished(CorruptEntry):
    """A file that a committed entry's marker lists is no longer in the store."""


def _connection_error(exc: BaseException) -> bool:
    names = {type(e).__name__ for e in _chain(exc)}
    return bool(names & {"EndpointConnectionError", "ConnectionClosedError", "ClientConnectorError",
                         "ServerDisconnectedError", "ConnectTimeoutError", "ReadTimeoutError",
                         "ClientOSError", "ConnectionRefusedError", "ConnectionResetError", "TimeoutError"})


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


class _CommittedStore(FsspecStore):
    """A read-only FsspecStore over one committed data folder: keys the marker lists must be there
    (a missing one raises :class:`EntryVanished`, not a silent fill value); other keys are absent
    without asking the store."""

    def __init__(self, fs, path: str, files: frozenset, where: str):
        super().__init__(fs=fs, read_only=True, path=path)
        self.files, self.where = files, where

    def with_read_only(self, read_only: bool = False):
        return type(self)(self.fs, self.path, self.files, self.where)

    async def get(self, key, prototype, byte_range=None):
        if key not in self.files:
            return None
        value = await super().get(key, prototype, byte_range)
        if value is None:
            raise EntryVanished(f"{self.where}: {key} is listed by the entry's marker but no longer in the store")
        return value

    async def get_partial_values(self, prototype, key_ranges):
        key_ranges = list(key_ranges)
        known = [(k, r) for k, r in key_ranges if k in self.files]
        got = iter(await super().get_partial_values(prototype, known) if known else [])
        out = []
        for key, _ in key_ranges:
            if key not in self.files:
                out.append(None)
                continue
            value = next(got)
            if value is None:
                raise EntryVanished(f"{self.where}: {key} is listed by the entry's marker but no longer in the store")
            out.append(value)
        return out

    async def exists(self, key: str) -> bool:
        return key in self.files


class ObjectStageCache(EntryChecks):
    """The cache under an fsspec URL; the same interface as :class:`storage.StageCache`."""

    def __init__(self, root: str, storage_options: dict | None = None):
        self.url = check_url(root)
        self.options = dict(storage_options or {})
        self.fs, self.base = fsspec.url_to_fs(self.url, **self.options)
        self.base = self.base.rstrip("/")
        self.root = self.url
        self.retry_s = float(os.environ.get(RETRY_ENV, "30"))
        self._afs = None

    # -- paths ---------------------------------------------------------------------------------
    def _entry_dir(self, stage: str, key: str) -> str:
        return f"{self.base}/entries/{stage}/{key}"

    def path(self, stage: str, key: str) -> str:
        """The entry's folder as a URL (its marker and data folders live under it)."""
        return f"{self.url}/entries/{stage}/{key}"

    def _url(self, path: str) -> str:
        return self.fs.unstrip_protocol(path)

    # -- store access with retries ---------------------------------------------------------------
    def _retry(self, what: str, fn, *args, **kwargs):
        deadline, delay = time.monotonic() + self.retry_s, 0.25
        while True:
            try:
                return fn(*args, **kwargs)
            except (FileNotFoundError, FileExistsError, KeyError):
                raise
            except Exception as exc:
                if not _connection_error(exc):
                    raise
                if time.monotonic() >= deadline:
                    raise StoreUnavailable(errno.EHOSTUNREACH, f"object store {self.url} unreachable while {what} "
                                                               f"(retried {self.retry_s:.0f} s): {exc}; nothing of "
                                                               f"this entry was committed, re-run to resume") from exc
                time.sleep(delay)
                delay = min(2 * delay, 4.0)
                self.fs.invalidate_cache()

    def _read_marker(self, stage: str, key: str) -> dict:
        path = f"{self._entry_dir(stage, key)}/{_MARKER}"
        try:
            raw = self._retry(f"reading {stage}/{key}", self.fs.cat_file, path)
        except FileNotFoundError:
            raise KeyError(f"{stage}/{key}") from None
        try:
            marker = json.loads(raw)
            assert isinstance(marker, dict) and isinstance(marker["files"], dict) and marker["data"]
        except Exception as exc:
            raise CorruptEntry(f"{self._url(path)}: unreadable completion marker ({exc})") from exc
        return marker

    def _put_if_absent(self, path: str, data: bytes) -> bool:
        """Create ``path`` with ``data`` unless it exists; True if this call created it."""
        if self.fs.protocol and "s3" in tuple(self.fs.protocol):
            bucket, _, key = path.partition("/")
            try:
                self._retry("committing", self.fs.call_s3, "put_object", Bucket=bucket, Key=key, Body=data,
                            IfNoneMatch="*")
                return True
            except FileExistsError:
                return False
            except Exception as exc:  # 409 ConditionalRequestConflict: a concurrent conditional PUT
                if "Conditional" in str(exc) or "PreconditionFailed" in str(exc):
                    return False
                raise
            finally:
                self.fs.invalidate_cache(path)
        if "file" in tuple(self.fs.protocol):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            try:
                with open(path, "xb") as fh:
                    fh.write(data)
                return True
            except FileExistsError:
                return False
        if self.fs.exists(path):  # verified marker: no conditional write on this store
            return False
        self.fs.pipe_file(path, data)
        self.fs.invalidate_cache(path)
        return self.fs.cat_file(path) == data

    # -- reading -------------------------------------------------------------------------------
    def exists(self, stage: str, key: str) -> bool:
        """A marker is present (not verified: see :meth:`verify`)."""
        try:
            self._read_marker(stage, key)
            return True
        except (KeyError, CorruptEntry):
            return False

    def _async_fs(self):
        if self._afs is None:
            fs, _ = fsspec.url_to_fs(self.url, asynchronous=True, **self.options)
            if not fs.async_impl:  # e.g. memory://: Zarr's wrapper runs it in a thread
                from zarr.storage._fsspec import _make_async

                fs = _make_async(fs)
            self._afs = fs
        return self._afs

    def open(self, stage: str, key: str, verify: bool = False, full: bool = False, copy: bool = True) -> CacheEntry:
        """Open a committed entry; raises KeyError if absent, CorruptEntry if broken.

        ``verify``: the store's listing of the data folder must match the marker's files and sizes
        (one LIST); ``full`` downloads and hashes every file against the marker's checksums.
        ``copy``: read a :data:`READ_THROUGH` stage from this machine's local copy (fetched once)."""
        marker = self._read_marker(stage, key)
        data = f"{self._entry_dir(stage, key)}/{marker['data']}"
        where = self._url(data)
        if copy and stage in READ_THROUGH and not full:
            # verified: the store must still hold what the copy stands for (a store that lost the
            # data since the commit would otherwise go on feeding this machine's later stages)
            return self._open_copy(stage, key, marker, data, where, verify)
        if verify:
            self._verify(data, marker, full, where)
        return _open_committed(stage, key, self._async_fs(), data, marker, where)

    # -- local read-through copies ----------------------------------------------------------------
    def _copy_dir(self, stage: str, key: str, marker: dict) -> Path:
        store_id = hashlib.sha256(self.url.encode()).hexdigest()[:12]
        return scratch_dir() / "readthrough" / store_id / stage / key / marker["data"]

    def _open_copy(self, stage: str, key: str, marker: dict, data: str, where: str,
                   verify: bool = False) -> CacheEntry:
        """The entry read from this machine's copy of its (immutable) data folder: fetched once and
        checked against the marker's checksums, or kept from this machine's own upload. The marker
        is still read from the store each time, so a deleted or replaced entry is never served;
        with ``verify`` the store's listing must also still match the marker (one LIST), so an
        entry whose data the store lost is not served from the copy either."""
        local = self._copy_dir(stage, key, marker)
        done = local.parent / (local.name + ".complete")
        sizes = marker.get("sizes", {})
        if not (done.is_file() and _sizes_match(local, sizes)):
            done.unlink(missing_ok=True)  # a partial or altered copy is replaced, never reused
            shutil.rmtree(local, ignore_errors=True)
            self._fetch_copy(data, marker, local, where)  # checks the listing itself
        elif verify:
            self._verify(data, marker, False, where)
        os.utime(done if done.is_file() else local, None)  # recently used: not evicted under a reader
        from zarr.storage._fsspec import _make_async

        return _open_committed(stage, key, _make_async(fsspec.filesystem("file")), str(local), marker, where,
                               f" (local copy {local})")

    def _fetch_copy(self, data: str, marker: dict, local: Path, where: str) -> None:
        tmp = local.parent / f".{local.name}.part-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True, exist_ok=True)
        try:
            self._verify(data, marker, False, where)  # names and sizes as committed (one LIST)
            names = sorted(marker["files"])
            self._retry("copying", self.fs.get, [f"{data}/{r}" for r in names], [str(tmp / r) for r in names])
            got = _file_checksums_all(tmp)
            for rel, digest in marker["files"].items():
                if got.get(rel) != digest:
                    raise CorruptEntry(f"{where}: {rel} changed after commit (checksum mismatch)")
            self._install_copy(tmp, local)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def _install_copy(self, folder: Path, local: Path) -> None:
        """Move a complete, checked data folder into place as the local copy (another thread or
        process that got there first wins; equal contents), then evict old copies over the limit."""
        local.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(folder, local)
        except OSError:
            if not local.is_dir():
                raise
        (local.parent / (local.name + ".complete")).touch()
        _evict_copies(scratch_dir() / "readthrough", float(os.environ.get(READ_THROUGH_ENV, "4096")) * 1e6)

    def _listing(self, data: str) -> dict[str, int]:
        found = self._retry("listing", self.fs.find, data, detail=True)
        return {p[len(data) + 1:]: int(info.get("size") or 0) for p, info in found.items()
                if info.get("type", "file") == "file"}

    def _verify(self, data: str, marker: dict, full: bool, where: str) -> None:
        self.fs.invalidate_cache(data)
        listed = self._listing(data)
        expected = marker["files"]
        if set(listed) != set(expected):
            missing, extra = sorted(set(expected) - set(listed)), sorted(set(listed) - set(expected))
            raise CorruptEntry(f"{where}: files differ from the commit (missing {missing[:3]}, extra {extra[:3]})")
        sizes = marker.get("sizes", {})
        for rel, size in listed.items():
            if rel in sizes and sizes[rel] != size:
                raise CorruptEntry(f"{where}: {rel} changed after commit (size {size}, committed {sizes[rel]})")
        if not full:
            return
        names = sorted(expected)
        for start in range(0, len(names), _UPLOAD_BATCH):
            batch = names[start:start + _UPLOAD_BATCH]
            blobs = self._retry("verifying", self.fs.cat, [f"{data}/{rel}" for rel in batch], on_error="return")
            for rel in batch:
                blob = blobs.get(f"{data}/{rel}")
                if not isinstance(blob, bytes) or hashlib.sha256(blob).hexdigest() != expected[rel]:
                    raise CorruptEntry(f"{where}: {rel} changed after commit (checksum mismatch)")

    def _open_for_hit(self, stage: str, key: str) -> CacheEntry:
        """A hit check verifies against the store's listing and makes no local copy."""
        return self.open(stage, key, verify=True, copy=False)

    # -- writing -------------------------------------------------------------------------------
    @contextmanager
    def writing(self, stage: str, key: str, replace: bool = False) -> Iterator[EntryWriter]:
        """Build the entry in local staging, upload its data, then commit the marker (see module
        docstring). Nothing is committed if the block raises or the upload fails."""
        writer_id = f"{_HOST}-{os.getpid()}-{uuid.uuid4().hex}"
        local = scratch_dir() / "staging" / f"{stage}-{key[:16]}-{writer_id}.zarr"
        local.parent.mkdir(parents=True, exist_ok=True)
        data_name = f"data-{writer_id}.zarr"
        data = f"{self._entry_dir(stage, key)}/{data_name}"
        intent = f"{self.base}/staging/{stage}-{key[:16]}-{writer_id}.json"
        uploaded = committed = False
        writer = None
        try:
            writer = EntryWriter(zarr.open_group(str(local), mode="w"))
            yield writer
            writer.close()
            _failpoint(stage, "written")
            writer.group.attrs["data"] = json.loads(canonical_json(writer.attrs))
            files = _file_checksums_all(local)
            sizes = {rel: (local / rel).stat().st_size for rel in files}
            self._retry("announcing the upload", self.fs.pipe_file, intent,
                        json.dumps({"stage": stage, "key": key, "data": data_name, "started": time.time()}).encode())
            uploaded = True
            self._upload(local, data, sorted(files), stage)
            self._check_upload(data, sizes)  # a store that lost objects mid-upload (a restart) gets no marker
            _failpoint(stage, "uploaded")
            marker = {"stage": stage, "key": key, "writer": writer_id, "data": data_name, "files": files,
                      "sizes": sizes, "written": time.time(),
                      "attrs_checksum": hashlib.sha256(canonical_json(writer.attrs).encode()).hexdigest()}
            won = self._commit(stage, key, data, data_name, json.dumps(marker).encode(), replace)
            if won:  # a store that restarted empty between the check and the marker got the marker alone
                try:
                    self._check_upload(data, sizes)
                except StoreUnavailable:
                    self._withdraw(stage, key, data_name)
                    raise
            committed = True  # from here on the data folder may be named by the marker: never removed below
            self._retry("finishing", self.fs.rm, intent)
            if won and stage in READ_THROUGH:  # this machine's copy of what it just uploaded
                self._install_copy(local, self._copy_dir(stage, key, marker))
        except OSError as exc:
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise CacheFull(exc.errno, f"no space left on the scratch file system at {local.parent} while "
                                           f"writing stage {stage!r}: nothing of it was committed") from exc
            if isinstance(exc, FileNotFoundError) and not committed:  # e.g. the bucket vanished (a store reset)
                raise FileNotFoundError(errno.ENOENT, f"writing stage {stage!r} to the object store {self.url}: "
                                                      f"{exc}; nothing of this entry was committed, re-run to "
                                                      f"resume") from exc
            raise
        except BaseException:
            if uploaded and not committed:  # our data folder is named by no marker: remove it (else clean_staging)
                try:
                    self.fs.rm(data, recursive=True)
                    self.fs.rm(intent)
                except Exception:
                    pass
            raise
        finally:
            if writer is not None:
                writer.abort()  # no write of a failed stage may land after the staging folder is gone
            shutil.rmtree(local, ignore_errors=True)

    def _upload(self, local: Path, data: str, names: list[str], stage: str) -> None:
        half = len(names) // 2
        for start in range(0, len(names), _UPLOAD_BATCH):
            batch = names[start:start + _UPLOAD_BATCH]
            if start <= half < start + len(batch) and half:
                self._retry("uploading", self.fs.put, [str(local / r) for r in batch[:half - start]],
                            [f"{data}/{r}" for r in batch[:half - start]])
                _failpoint(stage, "uploading")  # about half the files uploaded, no marker
                batch, start = batch[half - start:], half
            if batch:
                self._retry("uploading", self.fs.put, [str(local / r) for r in batch], [f"{data}/{r}" for r in batch])

    def _check_upload(self, data: str, sizes: dict[str, int]) -> None:
        """The store lists every uploaded file with its size (one LIST), else StoreUnavailable."""
        self.fs.invalidate_cache(data)
        listed = self._listing(data)
        lost = sorted(rel for rel, size in sizes.items() if listed.get(rel) != size)
        if lost:
            raise StoreUnavailable(errno.EIO, f"object store {self.url} does not list {len(lost)} of the {len(sizes)} "
                                              f"files just uploaded to {self._url(data)} (e.g. {lost[:2]}): it lost "
                                              f"them; nothing of this entry was committed, re-run to resume")

    def _withdraw(self, stage: str, key: str, data_name: str) -> None:
        """Remove the marker of ``stage``/``key`` if it still names ``data_name`` (this writer's)."""
        try:
            if self._read_marker(stage, key).get("data") != data_name:
                return  # another writer's commit stands
        except (KeyError, CorruptEntry):
            return
        self._retry("withdrawing a commit", self.fs.rm, f"{self._entry_dir(stage, key)}/{_MARKER}")
        self.fs.invalidate_cache(self._entry_dir(stage, key))

    def _commit(self, stage: str, key: str, data: str, data_name: str, marker: bytes, replace: bool) -> bool:
        """Commit the marker; False if another writer of the key had committed first."""
        path = f"{self._entry_dir(stage, key)}/{_MARKER}"
        if replace:
            try:
                old = self._read_marker(stage, key).get("data")
            except (KeyError, CorruptEntry):
                old = None
            self._retry("committing", self.fs.pipe_file, path, marker)
            self.fs.invalidate_cache(path)
            if old and old != data_name:  # readers may still be inside it: removed once this process ended
                self._retry("retiring", self.fs.pipe_file,
                            f"{self.base}/staging/retired_{stage}-{key[:16]}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex}.json",
                            json.dumps({"stage": stage, "key": key, "data": old, "started": time.time()}).encode())
            return True
        if not self._put_if_absent(path, marker):
            # another writer of this key committed first: its entry stands, ours was never named
            self._retry("discarding a duplicate", self.fs.rm, data, recursive=True)
            return False
        return True

    def put(self, stage: str, key: str, arrays: dict | None = None, attrs: dict | None = None,
            chunks: dict | None = None, replace: bool = False) -> CacheEntry:
        with self.writing(stage, key, replace) as out:
            for name, value in (arrays or {}).items():
                out.write(name, value, (chunks or {}).get(name))
            out.attrs.update(attrs or {})
        return self.open(stage, key)

    # -- housekeeping --------------------------------------------------------------------------
    def delete(self, stage: str, key: str) -> None:
        """Remove the marker (the entry is gone for readers at once), then its data."""
        folder = self._entry_dir(stage, key)
        try:
            self._retry("deleting", self.fs.rm, f"{folder}/{_MARKER}")
        except FileNotFoundError:
            pass
        try:
            self._retry("deleting", self.fs.rm, folder, recursive=True)
        except FileNotFoundError:
            pass
        self.fs.invalidate_cache(folder)

    def clean_staging(self, older_than_s: float = 0.0) -> int:
        """Remove what crashed writers left: data folders no marker names, of writers whose process
        (on this host) has ended or whose intent is older than ``older_than_s``; and entries a forced
        write replaced, once the replacing process has ended."""
        removed, now = 0, time.time()
        try:
            intents = self._retry("cleaning", self.fs.ls, f"{self.base}/staging", detail=False)
        except FileNotFoundError:
            return 0
        for item in intents:
            name = item.rsplit("/", 1)[-1]
            owner = _staging_owner(name[:-5] + ".zarr") if name.endswith(".json") else None
            try:
                info = json.loads(self.fs.cat_file(item))
            except Exception:
                info = {}
            dead = owner is not None and owner[0] == _HOST and not process_alive(owner[1])
            old = now - float(info.get("started", 0)) >= older_than_s
            if not (dead or old):
                continue
            if info.get("stage") and info.get("key") and info.get("data"):
                try:
                    named = self._read_marker(info["stage"], info["key"]).get("data")
                except (KeyError, CorruptEntry):
                    named = None
                if named != info["data"]:
                    try:
                        self.fs.rm(f"{self._entry_dir(info['stage'], info['key'])}/{info['data']}", recursive=True)
                    except FileNotFoundError:
                        pass
            self.fs.rm(item)
            removed += 1
        return removed

    def entries(self) -> list[dict]:
        """Committed and broken entries: stage, key, bytes (of the committed data), complete."""
        try:
            found = self._retry("listing", self.fs.find, f"{self.base}/entries", detail=True)
        except FileNotFoundError:
            return []
        prefix = f"{self.base}/entries/"
        groups: dict[tuple[str, str], dict[str, int]] = {}
        for path, info in found.items():
            parts = path[len(prefix):].split("/", 2)
            if len(parts) >= 3:
                groups.setdefault((parts[0], parts[1]), {})[parts[2]] = int(info.get("size") or 0)
        rows = []
        for (stage, key), files in sorted(groups.items()):
            try:
                data = self._read_marker(stage, key)["data"] if _MARKER in files else None
            except (KeyError, CorruptEntry):
                data = None
            size = sum(b for rel, b in files.items() if data and rel.startswith(data + "/"))
            rows.append({"stage": stage, "key": key, "bytes": size if data else sum(files.values()),
                         "complete": data is not None and any(rel.startswith(data + "/") for rel in files)})
        return rows


def _open_committed(stage: str, key: str, fs, path: str, marker: dict, url: str, note: str = "") -> CacheEntry:
    """The committed data folder at ``path`` (on ``fs``, async) as a read-only entry whose path is
    the store ``url``; ``note`` says where it is really read from (errors name both)."""
    where = url + note
    try:
        store = _CommittedStore(fs, path, frozenset(marker["files"]), where)
        group = zarr.open_group(store, mode="r", zarr_format=3)
    except CorruptEntry:
        raise
    except Exception as exc:
        raise CorruptEntry(f"{where}: unreadable ({exc})") from exc
    return CacheEntry(stage, key, url, group)


def _sizes_match(folder: Path, sizes: dict[str, int]) -> bool:
    try:
        return bool(sizes) and all((folder / rel).stat().st_size == size for rel, size in sizes.items())
    except OSError:
        return False


def _evict_copies(root: Path, limit_bytes: float) -> None:
    """Remove the least recently opened read-through copies while their total exceeds the limit,
    never one opened within the last hour."""
    copies = []
    for done in root.glob("*/*/*/*.complete"):
        folder = done.with_suffix("")
        try:
            used = max(done.stat().st_mtime, folder.stat().st_mtime)
            size = sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())
        except OSError:
            continue
        copies.append((used, size, done, folder))
    total = sum(c[1] for c in copies)
    now = time.time()
    for used, size, done, folder in sorted(copies):
        if total <= limit_bytes:
            break
        if now - used < _KEEP_RECENT_S:
            continue
        done.unlink(missing_ok=True)
        shutil.rmtree(folder, ignore_errors=True)
        total -= size


def _file_checksums_all(group_dir: Path) -> dict[str, str]:
    """SHA-256 of every file of a local staging group, its own metadata included (the marker lives
    outside the group here, so nothing in it changes after the checksums)."""
    sums = _file_checksums(group_dir)
    sums["zarr.json"] = hashlib.sha256((group_dir / "zarr.json").read_bytes()).hexdigest()
    return sums
