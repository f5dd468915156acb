"""Content-addressed cache of stage results in Zarr (see :mod:`storage.cache`)."""

from .cache import CacheEntry, CacheFull, ChunkReader, CorruptEntry, EntryWriter, StageCache
from .keys import canonical_json, stage_key

__all__ = ["CacheEntry", "CacheFull", "ChunkReader", "CorruptEntry", "EntryWriter", "StageCache", "canonical_json", "stage_key"]
