"""Content-addressed, crash-safe cache of stage results in Zarr v3.

Key: SHA-256 of the canonical JSON of (stage name, code fingerprint, stage config, input keys)
(:mod:`storage.keys`; what goes in per stage is declared in ``tasks/plan.py``); the root input
key is the content hash of the source video, so the same inputs give the same key on any machine.
An entry is a Zarr group ``<root>/entries/<stage>/<key>.zarr`` holding arrays and JSON attributes.

Commit protocol (a reader never sees a partial entry): write the group under
``<root>/staging/<stage>-<key>-<host>-<pid>-<uuid>.zarr``, compute a SHA-256 per stored file
(chunks and array metadata), write the ``complete`` marker with those checksums, then rename the
directory into place (atomic within one file system). If the destination already exists
(another writer of the same key won), the staging copy is discarded: equal keys mean equal
contents. A forced write (``replace=True``) swaps the new entry in atomically instead
(``renameat2(RENAME_EXCHANGE)`` on Linux; elsewhere the old one is moved aside first and readers
that find no entry open the moved-aside one), so a concurrent reader sees the old or the new
entry and never none; the old one is removed with the crashed writers' staging (its owner is
this process). Staging directories left by a crash are removed at start
(:meth:`StageCache.clean_staging`: a writer's host and pid are in the name). Floats use NaN as
the fill value, so a chunk missing after a crash reads as NaN (and fails verification) instead
of passing as zeros. Verification hashes the stored files, so it never decompresses.

Chunking: arrays whose first axis is time are chunked per frame (or a few frames), everything
else in one chunk; Blosc zstd level 3 with bit shuffle (flow fields dominate the bytes; the flow
task stores them as float16 rounded to 1/64 px, which compresses ~10x), except images (uint8
with 3+ axes: the decoded frames), which use Blosc lz4 without shuffling: natural frames hardly
compress, and lz4 writes and reads them 2-3x faster than zstd for 12% more bytes; bit shuffle
would gain another 10% of bytes but costs 3-6x the decompression time (docs/performance.md).

The root is a local directory. Object stores (fsspec URLs) would replace the rename by
"write the marker last" and are left for the scale-out issue.
"""

import errno
import functools
import hashlib
import json
import os
import queue
import shutil
import socket
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from anthrotap._process import process_alive

from .keys import canonical_json, stage_key

__all__ = ["stage_key", "StageCache", "CacheEntry", "CacheFull", "CorruptEntry", "EntryWriter", "ChunkReader", "canonical_json"]

_MARKER = "anthrotap_complete"
_OPEN_ATTEMPTS = 5  # look-ups of an entry that a forced replacement moves while it is opened
_ASIDE = ".aside-"  # <stage>/.<key>.aside-<uuid>.zarr: an entry being replaced (non-Linux path)
_COMPRESSOR = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")  # measured: docs/orchestration.md
#: Images (uint8, 3+ axes): natural frames compress little (zstd-3 1.31x, lz4 with bit shuffle
#: 1.19x, lz4 alone 1.08x) and every stage reads them, so the fast codec without the shuffle
#: (decompressing 230 640x360 frames: 0.09-0.28 s with bit shuffle, 0.02-0.04 s without;
#: ``bench/cache.py``'s frame_codecs, docs/performance.md)
_IMAGE_COMPRESSOR = BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle")


def _compressor(dtype, ndim: int) -> BloscCodec:
    """The codec of a stored array: lz4 for images (uint8 with 3+ axes), zstd-3 for the rest."""
    return _IMAGE_COMPRESSOR if np.dtype(dtype) == np.uint8 and ndim >= 3 else _COMPRESSOR


_HOST = socket.gethostname().replace("-", "_")

#: Fault injection for the crash tests: ``ANTHROTAP_FAILPOINT=<stage>:<point>`` makes this process
#: SIGKILL itself when writing that stage's entry reaches the point: ``written`` (every array in
#: staging, no completion marker) or ``marked`` (marker written, not yet renamed into place).
FAILPOINT_ENV = "ANTHROTAP_FAILPOINT"


def _failpoint(stage: str, point: str) -> None:
    if os.environ.get(FAILPOINT_ENV) == f"{stage}:{point}":
        import signal

        os.kill(os.getpid(), signal.SIGKILL)


def _staging_owner(name: str) -> tuple[str, int] | None:
    """(host, pid) of a staging directory name ``<stage>-<key>-<host>-<pid>-<uuid>.zarr``."""
    parts = name.split("-")
    if len(parts) < 5 or not parts[-2].isdigit():
        return None
    return parts[-3], int(parts[-2])


def _file_stats(group_dir: Path, files) -> dict[str, list[int]]:
    stats = {}
    for rel in files:
        st = (group_dir / rel).stat()
        stats[rel] = [st.st_size, st.st_mtime_ns]
    return stats


def _walk_stats(group_dir: Path) -> dict[str, list[int]]:
    """[size, mtime_ns] of every regular file under ``group_dir`` (relative POSIX paths), less
    the group's own ``zarr.json``: one ``scandir`` pass, one ``stat`` per file (a pathlib
    ``rglob`` and a second ``stat`` took 4x as long on a 40-chunk entry)."""
    found: dict[str, list[int]] = {}
    todo = [("", os.fspath(group_dir))]
    while todo:
        prefix, folder = todo.pop()
        with os.scandir(folder) as listing:
            for item in listing:
                rel = prefix + item.name
                if item.is_dir(follow_symlinks=False):
                    todo.append((rel + "/", item.path))
                elif item.is_file(follow_symlinks=False):
                    st = item.stat(follow_symlinks=False)
                    found[rel] = [st.st_size, st.st_mtime_ns]
    found.pop("zarr.json", None)
    return found


def _stats_match(group_dir: Path, stats: dict, files: dict) -> bool:
    """Whether the entry's files are exactly those of the commit, with the sizes and modification
    times recorded then (anything else, e.g. a symlink or a file gone, means a full check)."""
    if not stats or set(stats) != set(files):
        return False
    try:
        return _walk_stats(group_dir) == {rel: list(v) for rel, v in stats.items()}
    except FileNotFoundError:  # moved away meanwhile
        return False


@functools.lru_cache(maxsize=1)
def _renameat2():
    """libc's ``renameat2`` (None where the C library has none)."""
    import ctypes
    import ctypes.util

    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    return fn


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2`` with ``RENAME_EXCHANGE``); False where the
    system or file system cannot."""
    import ctypes

    renameat2 = _renameat2()
    if renameat2 is None:
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    if renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


class CacheFull(OSError):
    """The cache's file system ran out of space (or quota) while an entry was written; nothing
    of that entry was committed and earlier entries are untouched."""


class CorruptEntry(Exception):
    """A committed entry failed verification (missing marker, checksum mismatch, unreadable)."""


def _file_checksums(group_dir: Path) -> dict[str, str]:
    """SHA-256 of every stored file (chunks and array metadata) but the group's own metadata,
    which holds the marker (its data attributes are checked separately). Hashing the compressed
    files is cheaper than decompressing, and catches truncated, edited, missing or extra chunks."""
    sums = {}
    for file in sorted(group_dir.rglob("*")):
        rel = file.relative_to(group_dir).as_posix()
        if file.is_file() and rel != "zarr.json":
            h = hashlib.sha256()
            with open(file, "rb") as fh:
                while block := fh.read(1 << 22):
                    h.update(block)
            sums[rel] = h.hexdigest()
    return sums


def _chunks(shape: tuple, dtype: np.dtype, target_bytes: int = 4 << 20) -> tuple:
    """Per-frame chunks along axis 0 when a frame's slice is large, else one chunk."""
    if not shape:
        return ()
    item = np.dtype(dtype).itemsize
    total = int(np.prod(shape)) * item
    if total <= target_bytes or len(shape) < 2:
        return tuple(max(1, s) for s in shape)
    per_row = total // max(shape[0], 1)
    rows = max(1, target_bytes // max(per_row, 1))
    return (min(rows, shape[0]),) + tuple(max(1, s) for s in shape[1:])


class ChunkReader:
    """Read-only view of a stored array that reads blocks of ``read_ahead`` whole chunks along
    axis 0 and keeps the last two blocks: sequential ``reader[t]`` decompresses each chunk once
    (also with two threads reading at different places), and one read of several chunks costs
    Zarr's per-call overhead once and decompresses them in parallel (docs/performance.md,
    "Filter-only re-run"); memory is two blocks. Safe to share between threads.

    Supports ``shape``, ``dtype``, ``ndim``, ``len``, ``reader[t]`` (int), ``reader[t0:t1]``
    and, for anything else (or ``np.asarray``), the whole array.
    """

    def __init__(self, array: zarr.Array, read_ahead: int = 4):
        self._array = array
        self.shape = tuple(array.shape)
        self.dtype = np.dtype(array.dtype)
        self.ndim = len(self.shape)
        self._chunk_rows = int(array.chunks[0]) if self.ndim else 1
        self._rows = self._chunk_rows * max(1, int(read_ahead))
        self._recent: tuple = ()  # ((start, block), ...) newest first, replaced whole (thread-safe)

    def __len__(self) -> int:
        return self.shape[0]

    def _chunk(self, t: int) -> np.ndarray:
        recent = self._recent
        for s, block in recent:
            if s <= t < s + len(block):
                return block[t - s]
        start = (t // self._rows) * self._rows
        try:
            block = self._array[start:start + self._rows]
        except Exception:  # a chunk of the block is unreadable: the chunk holding t alone (which may read)
            start = (t // self._chunk_rows) * self._chunk_rows
            block = self._array[start:start + self._chunk_rows]
        self._recent = ((start, block),) + recent[:1]
        return block[t - start]

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)):
            t = int(key) + (self.shape[0] if key < 0 else 0)
            if not 0 <= t < self.shape[0]:
                raise IndexError(f"index {key} out of range for length {self.shape[0]}")
            return self._chunk(t)
        if isinstance(key, tuple) and key and isinstance(key[0], (int, np.integer)):
            return self[key[0]][key[1:]]
        return self._array[key]

    def __array__(self, dtype=None, copy=None):
        whole = self._array[...]
        return whole if dtype is None else whole.astype(dtype)

    def __iter__(self):
        return (self[t] for t in range(self.shape[0]))


@dataclass
class CacheEntry:
    """A committed entry, opened read-only."""

    stage: str
    key: str
    path: Path
    group: zarr.Group

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs.get("data", {}))

    def array(self, name: str) -> np.ndarray:
        return self.group[name][...]

    def lazy(self, name: str) -> ChunkReader:
        """The array ``name`` read chunk by chunk on access (frames, flows: never loaded whole)."""
        return ChunkReader(self.group[name])

    def arrays(self) -> dict:
        return {name: self.group[name][...] for name in self.group.array_keys()}


class EntryWriter:
    """The arrays and attributes of an entry being written (inside :meth:`StageCache.writing`).

    ``write`` stores a whole array; ``append`` grows an array along axis 0 block by block
    (buffered to whole chunks), so a stage can stream frames or flows without holding them.
    Whole chunks are compressed and written by a second thread while the stage produces the
    next ones (at most ``pending`` chunks wait; the codecs and the file writes release the GIL),
    in the order they were appended. A failed write is raised by the next ``append``,
    ``write`` or ``close``; :meth:`abort` stops the thread without writing what is left.
    """

    def __init__(self, group: zarr.Group, pending: int = 2):
        self.group = group
        self.attrs: dict = {}
        self._buffers: dict[str, list[np.ndarray]] = {}
        self._buffered: dict[str, int] = {}
        self._rows: dict[str, int] = {}  # chunk rows per array (the metadata is not read while the thread writes)
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, pending))
        self._worker: threading.Thread | None = None
        self._failure: BaseException | None = None
        self._aborted = False

    def write(self, name: str, value, chunks: tuple | None = None) -> None:
        self._drain()
        value = np.asarray(value)
        fill = np.nan if value.dtype.kind == "f" else 0
        chunk = chunks or _chunks(value.shape, value.dtype)
        arr = self.group.create_array(name, shape=value.shape, dtype=value.dtype, chunks=chunk or None,
                                      fill_value=fill, compressors=[_compressor(value.dtype, value.ndim)])
        if value.size:
            arr[...] = value

    def append(self, name: str, block) -> None:
        """Add ``block`` (n, ...) at the end of array ``name`` (created by the first call)."""
        self._raise_failure()
        block = np.asarray(block)
        if name not in self._buffers:
            self._drain()  # arrays are created here, never while the other thread writes
            fill = np.nan if block.dtype.kind == "f" else 0
            rows = _chunks((1 << 30,) + block.shape[1:], block.dtype)[0] if block.ndim > 1 else 1 << 16
            self.group.create_array(name, shape=(0,) + block.shape[1:], dtype=block.dtype,
                                    chunks=(rows,) + tuple(max(1, s) for s in block.shape[1:]), fill_value=fill,
                                    compressors=[_compressor(block.dtype, block.ndim)])
            self._buffers[name], self._buffered[name], self._rows[name] = [], 0, rows
        self._buffers[name].append(block)
        self._buffered[name] += len(block)
        if self._buffered[name] >= self._rows[name]:
            self._flush(name)

    def _flush(self, name: str) -> None:
        buffer = self._buffers[name]
        if buffer:
            block = np.concatenate(buffer)
            buffer.clear()
            self._buffered[name] = 0
            if self._worker is None:
                self._worker = threading.Thread(target=self._write_chunks, name="anthrotap-cache-write", daemon=True)
                self._worker.start()
            self._queue.put((name, block))  # blocks while `pending` chunks wait

    def _write_chunks(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._failure is None and not self._aborted:
                    name, block = item
                    self.group[name].append(block, axis=0)
            except BaseException as exc:  # noqa: BLE001 - raised in the stage's thread
                self._failure = exc
            finally:
                self._queue.task_done()

    def _drain(self) -> None:
        """Wait until every queued chunk is written; raise a failed write."""
        if self._worker is not None:
            self._queue.join()
        self._raise_failure()

    def _raise_failure(self) -> None:
        if self._failure is not None:
            raise self._failure

    def _stop(self) -> None:
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join()
            self._worker = None

    def close(self) -> None:
        """Write what is buffered and wait for every write (raising a failed one)."""
        for name in self._buffers:
            self._flush(name)
        self._stop()
        self._raise_failure()

    def abort(self) -> None:
        """Stop writing (a failed stage): queued chunks are dropped, the thread has ended on return."""
        self._aborted = True
        self._stop()


class EntryChecks:
    """What both caches (local :class:`StageCache`, :class:`storage.ObjectStageCache`) derive from
    their ``open``, ``delete`` and ``entries``: verification, hit checks and garbage collection."""

    def verify(self, stage: str, key: str, full: bool = True) -> bool:
        try:
            self.open(stage, key, verify=True, full=full)
            return True
        except (KeyError, CorruptEntry):
            return False

    def _open_for_hit(self, stage: str, key: str) -> CacheEntry:
        return self.open(stage, key, verify=True)

    def get_valid(self, stage: str, key: str) -> CacheEntry | None:
        """The entry if committed and verified; a corrupt one is deleted (to be recomputed)."""
        try:
            return self._open_for_hit(stage, key)
        except KeyError:
            return None
        except CorruptEntry:
            self.delete(stage, key)
            return None

    def gc(self, keep: set[tuple[str, str]]) -> list[tuple[str, str]]:
        """Delete every entry not in ``keep`` (pairs of stage, key); returns what was deleted."""
        removed = []
        for row in self.entries():
            pair = (row["stage"], row["key"])
            if pair not in keep:
                self.delete(*pair)
                removed.append(pair)
        return removed


class StageCache(EntryChecks):
    """The cache under one root directory."""

    def __init__(self, root):
        self.root = Path(root)
        self.entries_dir = self.root / "entries"
        self.staging_dir = self.root / "staging"
        self.entries_dir.mkdir(parents=True, exist_ok=True)
        self.staging_dir.mkdir(parents=True, exist_ok=True)

    def path(self, stage: str, key: str) -> Path:
        return self.entries_dir / stage / f"{key}.zarr"

    def clean_staging(self, older_than_s: float = 0.0) -> int:
        """Remove staging directories left by crashed writers: those of a process of this host
        that no longer runs, and any older than ``older_than_s`` (writers on other hosts)."""
        removed = 0
        now = time.time()
        for item in self.staging_dir.iterdir():
            owner = _staging_owner(item.name)
            dead = owner is not None and owner[0] == _HOST and not process_alive(owner[1])
            try:
                old = now - item.stat().st_mtime >= older_than_s
            except FileNotFoundError:
                continue
            if dead or old:
                shutil.rmtree(item, ignore_errors=True)
                removed += 1
        return removed

    def exists(self, stage: str, key: str) -> bool:
        """A committed entry with its marker is present (not verified: see :meth:`verify`)."""
        path = self.path(stage, key)
        if not path.is_dir():
            return False
        try:
            return bool(zarr.open_group(str(path), mode="r").attrs.get(_MARKER))
        except Exception:
            return False

    def open(self, stage: str, key: str, verify: bool = False, full: bool = False) -> CacheEntry:
        """Open a committed entry; raises KeyError if absent, CorruptEntry if broken.

        ``verify``: check the stored files against the commit's checksums; files whose size and
        modification time are unchanged are trusted unless ``full`` (``anthrotap cache verify``).
        """
        for attempt in range(_OPEN_ATTEMPTS):
            path = self._locate(stage, key)
            if path is None:
                raise KeyError(f"{stage}/{key}")
            try:
                group = zarr.open_group(str(path), mode="r")
                marker = group.attrs.get(_MARKER)
                break
            except Exception as exc:
                if attempt + 1 < _OPEN_ATTEMPTS:
                    continue  # e.g. moved by a replacement between the look-up and the open: look again
                raise CorruptEntry(f"{path}: unreadable ({exc})") from exc
        if not marker:
            raise CorruptEntry(f"{path}: no completion marker")
        entry = CacheEntry(stage, key, path, group)
        if verify:
            self._verify(entry, marker, full)
        return entry

    def _verify(self, entry: CacheEntry, marker: dict, full: bool = False) -> None:
        expected = marker.get("files", {})
        if not full and _stats_match(entry.path, marker.get("stats", {}), expected):
            return  # untouched since the commit: same files, sizes and modification times
        got = _file_checksums(entry.path)
        if set(got) != set(expected):
            missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
            raise CorruptEntry(f"{entry.path}: files differ from the commit (missing {missing[:3]}, extra {extra[:3]})")
        for rel, digest in expected.items():
            if got[rel] != digest:
                raise CorruptEntry(f"{entry.path}: {rel} changed after commit (checksum mismatch)")
        if marker.get("attrs_checksum") != hashlib.sha256(canonical_json(entry.attrs).encode()).hexdigest():
            raise CorruptEntry(f"{entry.path}: attributes changed after commit")

    def _locate(self, stage: str, key: str) -> Path | None:
        """The entry's directory: its place, or while a replacement without an atomic exchange is
        between its two renames, the moved-aside old entry; None if there is no entry."""
        final = self.path(stage, key)
        for _ in range(2):  # the second look comes after the replacing writer's next rename
            if final.is_dir():
                return final
            aside = sorted(final.parent.glob(f".{key}{_ASIDE}*.zarr"))
            if aside:
                return aside[0]
            time.sleep(0)
        return None

    def delete(self, stage: str, key: str) -> None:
        path = self.path(stage, key)
        if path.exists():
            trash = self.staging_dir / f"deleted-{uuid.uuid4().hex}"
            os.replace(path, trash)  # out of sight atomically, then removed
            shutil.rmtree(trash, ignore_errors=True)

    @contextmanager
    def writing(self, stage: str, key: str, replace: bool = False) -> Iterator[EntryWriter]:
        """Write an entry in staging and commit it atomically when the block ends without error
        (nothing is committed otherwise). Afterwards :meth:`open` gives the committed entry.

        ``replace``: a committed entry of the same key is replaced (``force``); otherwise it is
        kept and this one discarded (another writer of the same key won)."""
        staging = self.staging_dir / f"{stage}-{key[:16]}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex}.zarr"
        writer = None
        try:
            writer = EntryWriter(zarr.open_group(str(staging), mode="w"))
            yield writer
            writer.close()
            _failpoint(stage, "written")
            self._commit(staging, writer, stage, key, replace)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            raise CacheFull(exc.errno, f"no space left on the cache file system at {self.root} while writing "
                                       f"stage {stage!r}: nothing of it was committed and finished stages are "
                                       f"kept; free space and re-run to resume") from exc
        finally:
            if writer is not None:
                writer.abort()  # no write of a failed stage may land after the staging folder is gone
            if staging.exists():
                shutil.rmtree(staging, ignore_errors=True)

    def _commit(self, staging: Path, writer: EntryWriter, stage: str, key: str, replace: bool = False) -> None:
        attrs = json.loads(canonical_json(writer.attrs))
        group = writer.group
        group.attrs["data"] = attrs
        files = _file_checksums(staging)
        group.attrs[_MARKER] = {"files": files, "stats": _file_stats(staging, files), "stage": stage, "key": key,
                                "written": time.time(),
                                "attrs_checksum": hashlib.sha256(canonical_json(attrs).encode()).hexdigest()}
        final = self.path(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        _failpoint(stage, "marked")
        if replace and final.exists():
            self._replace(staging, final, stage, key)
            return
        try:
            os.rename(staging, final)
        except OSError:
            if not final.exists():
                raise
            # another writer committed the same key first; equal keys mean equal contents

    def _replace(self, staging: Path, final: Path, stage: str, key: str) -> None:
        """Put the committed ``staging`` in place of the entry at ``final``; the old entry goes to
        a staging name owned by this process (removed by :meth:`clean_staging` once it has ended,
        so that a reader still inside the old entry can finish)."""
        retired = self.staging_dir / f"replaced_{stage}-{key[:16]}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex}.zarr"
        if _exchange(staging, final):
            os.rename(staging, retired)  # staging now holds the old entry
            return
        aside = final.parent / f".{key}{_ASIDE}{uuid.uuid4().hex}.zarr"
        os.rename(final, aside)  # readers that miss ``final`` now open ``aside``
        try:
            os.rename(staging, final)
        except OSError:
            if not final.exists():
                os.rename(aside, final)  # put the old one back; nothing lost
                raise
        os.rename(aside, retired)

    def put(self, stage: str, key: str, arrays: dict | None = None, attrs: dict | None = None,
            chunks: dict | None = None, replace: bool = False) -> CacheEntry:
        """Write and commit an entry atomically (replacing one of the same key if ``replace``);
        returns the committed entry."""
        with self.writing(stage, key, replace) as out:
            for name, value in (arrays or {}).items():
                out.write(name, value, (chunks or {}).get(name))
            out.attrs.update(attrs or {})
        return self.open(stage, key)

    def entries(self) -> list[dict]:
        """Committed and broken entries: stage, key, bytes, complete."""
        rows = []
        for stage_dir in sorted(p for p in self.entries_dir.iterdir() if p.is_dir()):
            for path in sorted(p for p in stage_dir.glob("*.zarr") if not p.name.startswith(".")):
                key = path.name[:-5]
                size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
                rows.append({"stage": stage_dir.name, "key": key, "bytes": size,
                             "complete": self.exists(stage_dir.name, key)})
        return rows
