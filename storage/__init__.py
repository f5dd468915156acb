"""Content-addressed cache of stage results in Zarr (see :mod:`storage.cache`)."""

from .cache import CacheEntry, CorruptEntry, StageCache, stage_key

__all__ = ["CacheEntry", "CorruptEntry", "StageCache", "stage_key"]
