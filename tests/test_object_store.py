"""The stage cache on an object store, against a real S3-compatible server (moto's standalone
server, its own process on 127.0.0.1): the commit protocol (data first, marker last), racing
writers, tampering and vanished chunks, the cache commands on a store URL."""

import json
import subprocess
import sys
import threading

import fsspec
import numpy as np
import pytest

from storage import CorruptEntry, EntryVanished, ObjectStageCache, open_cache


def _frames(seed=0, n=12):
    return np.random.default_rng(seed).integers(0, 255, (n, 32, 48, 3), dtype=np.uint8)


def test_round_trip_verify_and_listing(bucket):
    cache = open_cache(f"{bucket}/cache")
    assert isinstance(cache, ObjectStageCache)
    frames, flow = _frames(), np.random.default_rng(1).normal(size=(11, 32, 48, 2)).astype(np.float16)
    with cache.writing("decode", "k" * 64) as out:  # streamed, as decode and flow write
        for t in range(0, 12, 5):
            out.append("frames", frames[t:t + 5])
        out.write("flow", flow)
        out.attrs["fps"] = 30.0
    entry = cache.open("decode", "k" * 64, verify=True)
    np.testing.assert_array_equal(entry.array("frames"), frames)
    np.testing.assert_array_equal(entry.lazy("frames")[7], frames[7])
    np.testing.assert_array_equal(entry.array("flow"), flow)
    assert entry.attrs == {"fps": 30.0} and str(entry.path).startswith(f"{bucket}/cache/entries/decode/")
    assert cache.verify("decode", "k" * 64, full=True)
    (row,) = cache.entries()
    assert row["stage"] == "decode" and row["complete"] and row["bytes"] > 0
    assert cache.get_valid("decode", "x" * 64) is None and not cache.exists("decode", "x" * 64)
    fs, base = fsspec.url_to_fs(bucket)
    marker = json.loads(fs.cat_file(f"{base}/cache/entries/decode/{'k' * 64}/marker.json"))
    assert marker["writer"] in marker["data"] and set(marker["files"]) == set(marker["sizes"])
    assert not fs.exists(f"{base}/cache/staging") or not fs.ls(f"{base}/cache/staging")  # intent removed


def test_tampered_and_vanished_chunks_are_caught(bucket):
    cache = open_cache(f"{bucket}/cache")
    cache.put("projection", "a" * 64, {"tracks": _frames()}, {})
    fs, _ = fsspec.url_to_fs(bucket)
    data = cache.open("projection", "a" * 64).path.split("://", 1)[1]
    chunks = sorted(p for p in fs.find(data) if "/c/" in p)
    # same size, other bytes: the listing check passes, the full check does not
    blob = bytearray(fs.cat_file(chunks[0]))
    blob[-1] ^= 0xFF
    fs.pipe_file(chunks[0], bytes(blob))
    assert cache.verify("projection", "a" * 64, full=False)
    assert not cache.verify("projection", "a" * 64, full=True)
    # a chunk removed after a reader opened the entry: reading it raises, it never reads as zeros
    cache.put("projection", "b" * 64, {"tracks": _frames(2)}, {}, chunks={"tracks": (1, 32, 48, 3)})
    entry = cache.open("projection", "b" * 64, verify=True)
    data = entry.path.split("://", 1)[1]
    fs.rm(f"{data}/tracks/c/5/0/0/0")
    with pytest.raises(EntryVanished):
        entry.lazy("tracks")[5]
    np.testing.assert_array_equal(entry.lazy("tracks")[4], _frames(2)[4])  # the rest still reads
    assert not cache.verify("projection", "b" * 64, full=False)  # the listing no longer matches
    assert cache.get_valid("projection", "b" * 64) is None and not cache.exists("projection", "b" * 64)  # deleted
    # a marker that does not parse
    fs.pipe_file(f"{cache.base}/entries/decode/{'c' * 64}/marker.json", b"{not json")
    with pytest.raises(CorruptEntry):
        cache.open("decode", "c" * 64)


def test_frames_are_read_from_a_checked_local_copy(bucket, tmp_path, monkeypatch):
    """Decoded frames (read many times per video) come from this machine's copy: the writer keeps
    its own upload; another machine fetches it once, checked against the marker's checksums."""
    cache = open_cache(f"{bucket}/cache")
    cache.put("decode", "d" * 64, {"frames": _frames(3)}, {"fps": 30.0}, chunks={"frames": (1, 32, 48, 3)})
    entry = cache.open("decode", "d" * 64, verify=True)
    assert "local copy" in entry.group.store.where  # the writer's own upload, nothing fetched
    np.testing.assert_array_equal(entry.array("frames"), _frames(3))
    fs, _ = fsspec.url_to_fs(bucket)
    data = cache.open("decode", "d" * 64, copy=False).path.split("://", 1)[1]
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "other-machine"))
    np.testing.assert_array_equal(cache.open("decode", "d" * 64).array("frames"), _frames(3))  # fetched
    assert list((tmp_path / "other-machine" / "readthrough").rglob("*.complete"))
    # a local copy altered on disk is fetched again, not served
    copy = next((tmp_path / "other-machine" / "readthrough").rglob("frames/c/1/0/0/0"))
    copy.write_bytes(b"x")
    np.testing.assert_array_equal(cache.open("decode", "d" * 64).array("frames"), _frames(3))
    # a chunk changed in the store (same size): a machine without a copy refuses it
    chunk = f"{data}/frames/c/2/0/0/0"
    blob = bytearray(fs.cat_file(chunk))
    blob[-1] ^= 0xFF
    fs.pipe_file(chunk, bytes(blob))
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "third-machine"))
    with pytest.raises(CorruptEntry, match="checksum"):
        cache.open("decode", "d" * 64)
    # a replaced entry is read from its new data folder, never from the old copy
    cache.put("decode", "d" * 64, {"frames": _frames(4)}, {"fps": 30.0}, replace=True)
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "other-machine"))
    np.testing.assert_array_equal(cache.open("decode", "d" * 64).array("frames"), _frames(4))
    # deleted from the store: gone for every machine, copy or not
    cache.delete("decode", "d" * 64)
    with pytest.raises(KeyError):
        cache.open("decode", "d" * 64)


def _race(cache, stage: str, key: str, seeds) -> None:
    """One writer per seed; all reach the commit together (a barrier before ``_commit``)."""
    barrier = threading.Barrier(len(seeds))
    original = ObjectStageCache._commit

    def commit_together(self, *args, **kwargs):
        barrier.wait(timeout=30)
        return original(self, *args, **kwargs)

    ObjectStageCache._commit = commit_together
    try:
        threads = [threading.Thread(target=cache.put, args=(stage, key, {"x": _frames(seed)}, {"seed": seed}))
                   for seed in seeds]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    finally:
        ObjectStageCache._commit = original


def test_two_writers_racing_on_one_key_leave_one_whole_entry(bucket):
    """Both writers upload complete data; both reach the commit together (a barrier); exactly one
    marker wins, the loser's data folder is removed, and the entry is entirely one writer's."""
    cache = open_cache(f"{bucket}/cache")
    _race(cache, "flow", "r" * 64, (10, 20))
    entry = cache.open("flow", "r" * 64, verify=True)
    seed = entry.attrs["seed"]
    np.testing.assert_array_equal(entry.array("x"), _frames(seed))  # never a mix of the two
    fs, _ = fsspec.url_to_fs(bucket)
    folders = [p for p in fs.ls(f"{cache.base}/entries/flow/{'r' * 64}") if p.endswith(".zarr")]
    assert len(folders) == 1 and cache.verify("flow", "r" * 64, full=True)


def test_racing_writers_on_a_store_without_conditional_writes(tmp_path, monkeypatch):
    """fsspec's memory store has no conditional PUT: the marker is written only if absent and read
    back ("verified marker"). Writers racing through the commit still leave one whole entry."""
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "scratch"))
    cache = open_cache(f"memory://race-{tmp_path.name}/cache")
    _race(cache, "projection", "m" * 64, (1, 2, 3))
    entry = cache.open("projection", "m" * 64, verify=True)
    np.testing.assert_array_equal(entry.array("x"), _frames(entry.attrs["seed"]))  # one writer's, whole
    assert cache.verify("projection", "m" * 64, full=True)


def test_forced_replacement_keeps_the_old_data_for_open_readers(bucket):
    cache = open_cache(f"{bucket}/cache")
    cache.put("filtering", "f" * 64, {"keep": np.arange(5)}, {"v": 1})
    reader = cache.open("filtering", "f" * 64)
    cache.put("filtering", "f" * 64, {"keep": np.arange(5) * 2}, {"v": 2}, replace=True)
    np.testing.assert_array_equal(cache.open("filtering", "f" * 64).array("keep"), np.arange(5) * 2)
    np.testing.assert_array_equal(reader.array("keep"), np.arange(5))  # still readable
    assert cache.clean_staging(older_than_s=3600) == 0  # its replacer (this process) still runs
    assert cache.clean_staging(older_than_s=0.0) == 1  # ... unless the retired entry is old enough
    with pytest.raises(EntryVanished):
        reader.group["keep"][...]


def test_credentials_in_the_url_are_refused(bucket):
    with pytest.raises(ValueError, match="credentials"):
        open_cache("s3://AKIA:secret@bucket/cache")


def test_cache_commands_on_a_store_url(bucket):
    root = f"{bucket}/cache"
    cache = open_cache(root)
    cache.put("projection", "a" * 64, {"frames": _frames()}, {})
    cache.put("mesh_recovery", "b" * 64, {"x": np.ones(4)}, {})

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "anthrotap.cli", "cache", *args, "--cache", root],
                              capture_output=True, text=True, timeout=120)

    ls = cli("ls")
    assert ls.returncode == 0 and ls.stdout.count("complete") == 2, ls.stderr
    du = cli("du")
    assert "total" in du.stdout and "    2 entries" in du.stdout
    assert cli("verify").returncode == 0
    fs, _ = fsspec.url_to_fs(bucket)
    chunk = next(p for p in fs.find(cache.open("projection", "a" * 64).path.split("://", 1)[1]) if "/c/" in p)
    fs.pipe_file(chunk, b"junk")
    bad = cli("verify", "--delete")
    assert bad.returncode == 1 and "CORRUPT projection/" in bad.stderr
    assert [r["stage"] for r in cache.entries()] == ["mesh_recovery"]
    gc = cli("gc")  # no inputs given: nothing is referenced, everything goes
    assert gc.returncode == 0 and cache.entries() == []


def test_an_unreachable_store_fails_clearly_and_commits_nothing(tmp_path, monkeypatch, s3_server):
    """No server on the port: the write is retried for ANTHROTAP_STORE_RETRY_S, then raises
    StoreUnavailable naming the store; nothing is left in the local staging folder."""
    from storage import StoreUnavailable
    from storage.testing import free_port

    monkeypatch.setenv("AWS_ENDPOINT_URL", f"http://127.0.0.1:{free_port()}")  # nothing listens there
    monkeypatch.setenv("ANTHROTAP_STORE_RETRY_S", "1")
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "scratch"))
    cache = ObjectStageCache("s3://nowhere/cache", {"skip_instance_cache": True, "config_kwargs": {"retries": {"max_attempts": 1}}})
    with pytest.raises(StoreUnavailable, match="s3://nowhere/cache unreachable"):
        cache.put("decode", "u" * 64, {"frames": _frames()}, {})
    assert not any((tmp_path / "scratch" / "staging").iterdir())


def test_a_failure_after_the_commit_leaves_the_committed_entry_whole(bucket, monkeypatch):
    """The writer fails after its marker is in (here: keeping its local copy): the entry it
    committed stays whole; only a writer that never committed removes its data folder."""
    cache = open_cache(f"{bucket}/cache")

    def fail(*args, **kwargs):
        raise RuntimeError("local disk gone")

    monkeypatch.setattr(ObjectStageCache, "_install_copy", fail)
    with pytest.raises(RuntimeError):
        cache.put("decode", "w" * 64, {"frames": _frames(5)}, {"fps": 30.0})
    monkeypatch.undo()
    assert cache.verify("decode", "w" * 64, full=True)
    np.testing.assert_array_equal(cache.open("decode", "w" * 64).array("frames"), _frames(5))


def test_data_lost_before_the_marker_lands_leaves_no_committed_entry(bucket, monkeypatch):
    """The store loses the uploaded data between the upload check and the marker (a store that
    restarted empty, the marker then written to the new one): the writer must not leave a marker
    that names nothing, nor keep a local copy that would serve the entry on this machine."""
    from storage import StoreUnavailable

    cache = open_cache(f"{bucket}/cache")
    fs, _ = fsspec.url_to_fs(bucket)
    commit = ObjectStageCache._commit

    def lose_then_commit(self, stage, key, data, *args):
        fs.rm(data, recursive=True)  # the store forgets the data folder just uploaded
        fs.invalidate_cache()
        return commit(self, stage, key, data, *args)

    monkeypatch.setattr(ObjectStageCache, "_commit", lose_then_commit)
    with pytest.raises(StoreUnavailable, match="lost"):
        cache.put("decode", "l" * 64, {"frames": _frames(3)}, {"fps": 30.0})
    monkeypatch.undo()
    assert not cache.exists("decode", "l" * 64)
    assert not [r for r in cache.entries() if r["complete"]]
    with pytest.raises(KeyError):
        cache.open("decode", "l" * 64)
    # the same write on a store that keeps its data commits as usual
    cache.put("decode", "l" * 64, {"frames": _frames(3)}, {"fps": 30.0})
    np.testing.assert_array_equal(cache.open("decode", "l" * 64, verify=True).array("frames"), _frames(3))


def test_a_verified_open_of_a_locally_copied_entry_checks_the_store(bucket, tmp_path, monkeypatch):
    """A decode entry whose data the store lost after the commit: this machine still holds its
    copy, but a verified open (what every stage does with its inputs) must say the entry is broken
    instead of serving the copy, so that nothing downstream is committed from an entry the store
    no longer has."""
    monkeypatch.setenv("ANTHROTAP_SCRATCH", str(tmp_path / "scratch"))
    cache = open_cache(f"{bucket}/cache")
    cache.put("decode", "v" * 64, {"frames": _frames(4)}, {"fps": 30.0})
    np.testing.assert_array_equal(cache.open("decode", "v" * 64, verify=True).array("frames"), _frames(4))
    fs, _ = fsspec.url_to_fs(bucket)
    data = cache.open("decode", "v" * 64, copy=False).path.split("://", 1)[1]
    fs.rm(data, recursive=True)
    fs.invalidate_cache()
    with pytest.raises(CorruptEntry, match="missing"):
        cache.open("decode", "v" * 64, verify=True)
    # an unverified open still reads this machine's checked copy (the marker is still there)
    np.testing.assert_array_equal(cache.open("decode", "v" * 64).array("frames"), _frames(4))


def test_a_vanished_bucket_fails_the_write_naming_the_store(bucket):
    """A store reset between runs (moto, MinIO wiped) loses the bucket: the write must fail with an
    error that names the store, commit nothing, and work again once the bucket is back."""
    cache = open_cache(f"{bucket}/cache")
    fs, name = fsspec.url_to_fs(bucket)
    fs.rmdir(name)
    fs.invalidate_cache()
    with pytest.raises(FileNotFoundError, match=f"{bucket}/cache.*nothing of this entry was committed"):
        with cache.writing("decode", "v" * 64) as out:
            out.write("frames", _frames())
    fs.mkdir(name)
    assert cache.entries() == [] and cache.get_valid("decode", "v" * 64) is None
    with cache.writing("decode", "v" * 64) as out:
        out.write("frames", _frames())
    assert cache.verify("decode", "v" * 64, full=True)
