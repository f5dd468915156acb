"""Content-addressed cache of stage results in Zarr: a local folder (:mod:`storage.cache`) or an
object store (:mod:`storage.objstore`); :func:`open_cache` picks by the root."""

from .cache import CacheEntry, CacheFull, ChunkReader, CorruptEntry, EntryWriter, StageCache
from .keys import canonical_json, stage_key
from .objstore import EntryVanished, ObjectStageCache, StoreUnavailable, is_url

__all__ = ["CacheEntry", "CacheFull", "ChunkReader", "CorruptEntry", "EntryVanished", "EntryWriter", "ObjectStageCache",
           "StageCache", "StoreUnavailable", "canonical_json", "is_url", "open_cache", "stage_key"]


def open_cache(root) -> "StageCache | ObjectStageCache":
    """The cache under ``root``: a local path (or ``file://`` URL) or an fsspec URL such as
    ``s3://bucket/prefix`` (endpoint and credentials from the environment)."""
    text = str(root)
    if is_url(text):
        return ObjectStageCache(text)
    return StageCache(text[len("file://"):] if text.startswith("file://") else text)
