"""Content-addressed cache of stage results in Zarr (see :mod:`storage.cache`)."""

from .cache import CacheEntry, CacheFull, ChunkReader, CorruptEntry, EntryWriter, StageCache, stage_key

__all__ = ["CacheEntry", "CacheFull", "ChunkReader", "CorruptEntry", "EntryWriter", "StageCache", "stage_key"]
