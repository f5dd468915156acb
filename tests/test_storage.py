"""The content-addressed Zarr cache: keys, atomic commits, verification, cleanup."""

import json
import threading
from pathlib import Path

import numpy as np
import pytest
import zarr

from anthrotap.filtering import FilterParams
from storage import CacheFull, CorruptEntry, StageCache, stage_key


def test_keys_are_deterministic_and_change_with_every_part():
    code = {"digest": "d1", "libraries": {"numpy": "2.0"}, "models": {}}
    base = stage_key("filtering", code, FilterParams(), {"flow": "a", "projection": "b"})
    assert base == stage_key("filtering", dict(reversed(list(code.items()))), FilterParams(),
                             {"projection": "b", "flow": "a"})  # order-free
    assert len(base) == 64
    assert base != stage_key("filtering", {**code, "digest": "d2"}, FilterParams(), {"flow": "a", "projection": "b"})
    assert base != stage_key("filtering", {**code, "libraries": {"numpy": "2.1"}}, FilterParams(),
                             {"flow": "a", "projection": "b"})
    assert base != stage_key("filtering", code, FilterParams(tau_dist=2.0), {"flow": "a", "projection": "b"})
    assert base != stage_key("filtering", code, FilterParams(), {"flow": "c", "projection": "b"})
    assert base != stage_key("metrics", code, FilterParams(), {"flow": "a", "projection": "b"})


def test_put_open_roundtrip(tmp_path):
    cache = StageCache(tmp_path)
    arrays = {"flow": np.random.default_rng(0).normal(size=(5, 20, 30, 2)).astype(np.float16),
              "mask": np.array([[True, False]]), "empty": np.zeros((0, 3), np.float32)}
    cache.put("flow", "k1", arrays, {"fps": 30.0, "name": "x"})
    entry = cache.open("flow", "k1", verify=True)
    for name, value in arrays.items():
        np.testing.assert_array_equal(entry.array(name), value)
    assert entry.attrs == {"fps": 30.0, "name": "x"}
    assert cache.exists("flow", "k1") and not cache.exists("flow", "k2")
    assert [(r["stage"], r["key"], r["complete"]) for r in cache.entries()] == [("flow", "k1", True)]
    assert not any(cache.staging_dir.iterdir())


def _chunk_files(path: Path, name: str):
    return [f for f in (path / name).rglob("*") if f.is_file() and f.name != "zarr.json"]


def test_tampered_and_truncated_entries_are_detected_and_dropped(tmp_path):
    cache = StageCache(tmp_path)
    cache.put("s", "a", {"x": np.arange(1000, dtype=np.float32)})
    cache.put("s", "b", {"x": np.arange(1000, dtype=np.float32)}, {"n": 1})
    chunk = _chunk_files(cache.path("s", "a"), "x")[0]
    chunk.write_bytes(chunk.read_bytes()[:-7])  # truncated chunk
    with pytest.raises(CorruptEntry):
        cache.open("s", "a", verify=True)
    assert cache.get_valid("s", "a") is None and not cache.path("s", "a").exists()  # deleted for recompute
    meta = cache.path("s", "b") / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["data"]["n"] = 2  # edited metadata
    meta.write_text(json.dumps(doc))
    assert not cache.verify("s", "b")


def test_the_quick_check_trusts_only_untouched_files(tmp_path):
    """verify=True skips checksums only while the files, sizes and mtimes are the commit's: a
    same-size rewrite, an extra file or a nested file gone each fall through to the full check."""
    cache = StageCache(tmp_path)
    for key in "abc":
        cache.put("s", key, {"x": np.arange(4000, dtype=np.float32).reshape(4, 1000)})
    cache.open("s", "a", verify=True)  # untouched: passes
    chunk = _chunk_files(cache.path("s", "a"), "x")[0]
    data = bytearray(chunk.read_bytes())
    data[-1] ^= 0xFF
    chunk.write_bytes(bytes(data))  # same size, other bytes (a new mtime)
    with pytest.raises(CorruptEntry, match="checksum"):
        cache.open("s", "a", verify=True)
    (cache.path("s", "b") / "x" / "stray.bin").write_bytes(b"\0")
    with pytest.raises(CorruptEntry, match="extra"):
        cache.open("s", "b", verify=True)
    (cache.path("s", "c") / "x" / "zarr.json").unlink()
    with pytest.raises(CorruptEntry, match="missing"):
        cache.open("s", "c", verify=True)


def test_missing_chunks_read_as_nan_and_fail_verification(tmp_path):
    cache = StageCache(tmp_path)
    cache.put("s", "a", {"x": np.ones((8, 600, 600), np.float32)})  # chunked per frame
    files = _chunk_files(cache.path("s", "a"), "x")
    assert len(files) > 1
    files[0].unlink()
    assert np.isnan(zarr.open_group(str(cache.path("s", "a")), mode="r")["x"][...]).any()
    assert not cache.verify("s", "a")


def test_uncommitted_writes_are_invisible_and_cleaned(tmp_path):
    cache = StageCache(tmp_path)
    import socket

    dead_pid = 2 ** 22 + 12345  # above the usual pid_max: no such process
    partial = cache.staging_dir / f"flow-abc-{socket.gethostname().replace('-', '_')}-{dead_pid}-u1.zarr"
    live = cache.staging_dir / f"flow-abd-{socket.gethostname().replace('-', '_')}-{__import__('os').getpid()}-u2.zarr"
    live.mkdir()
    zarr.open_group(str(partial), mode="w").create_array("x", shape=(3,), dtype="f4")
    (cache.entries_dir / "flow").mkdir()
    zarr.open_group(str(cache.path("flow", "nomarker")), mode="w")  # a group without the marker
    assert not cache.exists("flow", "nomarker")
    with pytest.raises(CorruptEntry, match="marker"):
        cache.open("flow", "nomarker")
    assert cache.clean_staging(older_than_s=3600) == 1 and not partial.exists() and live.exists()


def test_concurrent_writers_of_one_key(tmp_path):
    cache = StageCache(tmp_path)
    value = np.arange(200000, dtype=np.float64)
    errors = []

    def write():
        try:
            StageCache(tmp_path).put("s", "same", {"x": value})
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=write) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    np.testing.assert_array_equal(cache.open("s", "same", verify=True).array("x"), value)
    assert not any(cache.staging_dir.iterdir())


def test_gc_keeps_only_what_is_referenced(tmp_path):
    cache = StageCache(tmp_path)
    for key in "abc":
        cache.put("s", key, {"x": np.zeros(2)})
    assert sorted(cache.gc({("s", "b")})) == [("s", "a"), ("s", "c")]
    assert [r["key"] for r in cache.entries()] == ["b"]


def test_streamed_entry_equals_the_array_and_reads_chunk_by_chunk(tmp_path):
    cache = StageCache(tmp_path)
    frames = np.random.default_rng(0).integers(0, 255, (23, 360, 640, 3), dtype=np.uint8)
    with cache.writing("decode", "s" * 64) as out:
        for frame in frames:
            out.append("frames", frame[None])
        out.append("empty", np.zeros((0, 4), np.float16))
        out.attrs["fps"] = 25.0
    entry = cache.open("decode", "s" * 64, verify=True, full=True)
    assert entry.attrs == {"fps": 25.0}
    stored = entry.group["frames"]
    assert stored.shape == frames.shape and 1 < stored.chunks[0] < len(frames)  # several chunks, several frames each
    reader = entry.lazy("frames")
    assert len(reader) == 23 and reader.dtype == np.uint8
    for t in list(range(23)) + [-1, 5, 0]:
        np.testing.assert_array_equal(reader[t], frames[t])
    np.testing.assert_array_equal(reader[3:9], frames[3:9])
    np.testing.assert_array_equal(reader[7, 10:20, 5], frames[7, 10:20, 5])
    np.testing.assert_array_equal(np.asarray(reader), frames)
    with pytest.raises(IndexError):
        reader[23]
    assert entry.group["empty"].shape == (0, 4)


def test_images_are_stored_with_lz4_and_the_rest_with_zstd(tmp_path):
    """Decoded frames (uint8 images, streamed or whole) use the fast codec without a shuffle (bit
    shuffle costs 3-6x the decompression); flows, masks of two axes and tables keep zstd with bit
    shuffle; every array reads back bit for bit."""
    cache = StageCache(tmp_path)
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, (9, 64, 96, 3), dtype=np.uint8)
    flow = rng.normal(0, 2, (8, 64, 96, 2)).astype(np.float16)
    table = rng.integers(0, 255, (40, 7), dtype=np.uint8)
    with cache.writing("decode", "c" * 64) as out:
        for frame in frames:
            out.append("frames", frame[None])
        out.write("whole", frames)
        out.write("flow", flow)
        out.write("table", table)
    entry = cache.open("decode", "c" * 64, verify=True, full=True)

    def codec(name, field="cname"):
        blosc = [c for c in entry.group[name].compressors if type(c).__name__ == "BloscCodec"]
        value = getattr(blosc[0], field)
        return value.value if hasattr(value, "value") else str(value)

    assert codec("frames") == "lz4" and codec("whole") == "lz4"
    assert codec("frames", "shuffle") == "noshuffle" and codec("whole", "shuffle") == "noshuffle"
    assert codec("flow") == "zstd" and codec("table") == "zstd"
    assert codec("flow", "shuffle") == "bitshuffle"
    for name, value in (("frames", frames), ("whole", frames), ("flow", flow), ("table", table)):
        np.testing.assert_array_equal(entry.array(name), value)


def test_a_failing_streamed_write_commits_nothing(tmp_path):
    cache = StageCache(tmp_path)
    with pytest.raises(RuntimeError, match="decoder died"):
        with cache.writing("decode", "f" * 64) as out:
            out.append("frames", np.zeros((3, 8, 8, 3), np.uint8))
            raise RuntimeError("decoder died")
    assert not cache.exists("decode", "f" * 64)
    assert list(cache.staging_dir.iterdir()) == []


def _writer_threads() -> list:
    return [t for t in threading.enumerate() if t.name == "anthrotap-cache-write" and t.is_alive()]


def test_a_stage_failing_while_chunks_are_written_leaves_nothing_behind(tmp_path):
    """Whole chunks are written by a second thread: a stage that fails with chunks still queued
    commits nothing, and no write lands in staging after the entry's folder is removed."""
    cache = StageCache(tmp_path)
    frames = np.random.default_rng(2).integers(0, 255, (30, 360, 640, 3), dtype=np.uint8)  # 5 chunks
    with pytest.raises(RuntimeError, match="decoder died"):
        with cache.writing("decode", "g" * 64) as out:
            for frame in frames:
                out.append("frames", frame[None])
            raise RuntimeError("decoder died")
    assert not _writer_threads()
    assert not cache.exists("decode", "g" * 64)
    assert list(cache.staging_dir.iterdir()) == []


@pytest.fixture
def tiny_fs(tmp_path):
    """A 2 MB tmpfs (root only): room for small entries, not for a 4 MB chunk of frames."""
    import subprocess

    mount = tmp_path / "tiny"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2048k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def test_a_chunk_write_failing_in_the_writer_thread_is_a_clear_cache_full(tiny_fs):
    """The disk fills while the second thread writes a chunk: the stage gets CacheFull (naming the
    cache), the entry is not committed, an earlier entry stays readable, and the thread has ended."""
    cache = StageCache(tiny_fs / "cache")
    cache.put("projection", "p" * 64, {"tracks": np.arange(12.0).reshape(3, 2, 2)})
    frames = np.random.default_rng(3).integers(0, 255, (12, 360, 640, 3), dtype=np.uint8)  # incompressible
    with pytest.raises(CacheFull, match=str(tiny_fs)):
        with cache.writing("decode", "h" * 64) as out:
            for frame in frames:
                out.append("frames", frame[None])
    assert not _writer_threads()
    assert not cache.exists("decode", "h" * 64)
    assert list(cache.staging_dir.iterdir()) == []
    np.testing.assert_array_equal(cache.open("projection", "p" * 64, verify=True).array("tracks"),
                                  np.arange(12.0).reshape(3, 2, 2))


def test_replace_swaps_the_entry_in_and_plain_commit_keeps_the_first(tmp_path):
    cache = StageCache(tmp_path)
    cache.put("filtering", "k", {"x": np.zeros(3)}, {"v": "old"})
    cache.put("filtering", "k", {"x": np.ones(3)}, {"v": "second writer"})  # same key, not forced: first wins
    assert cache.open("filtering", "k").attrs == {"v": "old"}
    cache.put("filtering", "k", {"x": np.full(3, 2.0)}, {"v": "new"}, replace=True)  # force
    entry = cache.open("filtering", "k", verify=True, full=True)
    assert entry.attrs == {"v": "new"} and (entry.array("x") == 2).all()
    assert [r["key"] for r in cache.entries()] == ["k"]
    retired = [p.name for p in cache.staging_dir.iterdir()]
    assert len(retired) == 1 and retired[0].startswith("replaced_filtering-")  # the old entry, owned by this process
    assert cache.clean_staging(older_than_s=3600) == 0  # kept while its owner runs: a reader may be inside it
    cache.clean_staging(older_than_s=0.0)
    assert not any(cache.staging_dir.iterdir())


@pytest.mark.parametrize("exchange", [True, False], ids=["renameat2", "move-aside"])
def test_readers_never_miss_an_entry_while_it_is_replaced(tmp_path, monkeypatch, exchange):
    import storage.cache as cache_module

    if not exchange:  # file systems / systems without RENAME_EXCHANGE take the move-aside path
        monkeypatch.setattr(cache_module, "_exchange", lambda a, b: False)
    cache = StageCache(tmp_path)
    cache.put("flow", "k", {"x": np.zeros(1000)}, {"v": -1})
    stop, seen, errors = threading.Event(), set(), []

    def read():
        while not stop.is_set():
            try:
                seen.add(cache.open("flow", "k").attrs["v"])
            except Exception as exc:  # KeyError would mean "no entry" for an instant
                errors.append(repr(exc))

    readers = [threading.Thread(target=read) for _ in range(3)]
    for r in readers:
        r.start()
    for i in range(40):
        cache.put("flow", "k", {"x": np.full(1000, float(i))}, {"v": i}, replace=True)
    stop.set()
    for r in readers:
        r.join()
    assert errors == []
    assert cache.open("flow", "k", verify=True, full=True).attrs == {"v": 39}
    assert len(seen) > 1
