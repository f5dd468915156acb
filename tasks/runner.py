"""The cache-or-compute step every stage task shares, and the cache-hit mark in the UI."""

import logging
import time
from typing import Callable

from storage import open_cache

from .refs import StageRef

__all__ = ["run_stage", "open_input"]


def _logger():
    try:
        from prefect import get_run_logger

        return get_run_logger()
    except Exception:  # outside a Prefect run (library use)
        return logging.getLogger("anthrotap.tasks")


def _mark(stage: str, hit: bool) -> None:
    """Rename the running task run to say hit or miss (visible in the UI's run graph and lists).

    The name is set on the engine's own task-run record, which its next state change reports:
    renaming it through the API (as before) was undone by that report, and cost a request."""
    try:
        from prefect.context import TaskRunContext

        ctx = TaskRunContext.get()
        if ctx is not None and ctx.task.name == stage:  # not when stages run inline in one task
            ctx.task_run.name = f"{stage} · {'cache hit' if hit else 'computed'}"
    except Exception:  # the mark is a convenience; never fail a stage for it
        pass


def run_stage(cache_root: str, stage: str, key: str, compute: Callable, force: bool = False,
              streaming: bool = False) -> StageRef:
    """Return the committed entry ``stage``/``key``, computing it if needed.

    ``key`` comes from :func:`tasks.plan.stage_key_for`, so that planned and computed keys agree.

    ``compute(cache)`` returns (arrays, attrs); it is called only on a miss (or when forced),
    and a corrupt committed entry counts as a miss (it is deleted and recomputed). ``force``
    recomputes and replaces the committed entry (readers see the old or the new one, never none).
    With ``streaming``, ``compute(cache, out)`` writes into an :class:`storage.EntryWriter`
    instead (``out.append`` block by block, ``out.attrs``): frames and flows never sit whole in
    memory. Either way the entry is committed only when ``compute`` returns.
    """
    cache = open_cache(cache_root)
    log = _logger()
    start = time.perf_counter()
    if not force and cache.get_valid(stage, key) is not None:
        log.info("%s: cache hit %s", stage, key[:12])
        _mark(stage, True)
        return StageRef(stage=stage, key=key, hit=True, seconds=time.perf_counter() - start)
    if streaming:
        with cache.writing(stage, key, replace=force) as out:
            compute(cache, out)
    else:
        arrays, attrs = compute(cache)
        cache.put(stage, key, arrays, attrs, replace=force)
    seconds = time.perf_counter() - start
    log.info("%s: computed %s in %.2f s", stage, key[:12], seconds)
    _mark(stage, False)
    return StageRef(stage=stage, key=key, hit=False, seconds=seconds)


def open_input(cache, ref: StageRef):
    """The committed entry behind a reference (verified); one that has gone since it was committed
    (deleted, or lost by the store) raises CorruptEntry naming the cache, not a bare KeyError."""
    from storage import CorruptEntry

    try:
        return cache.open(ref.stage, ref.key, verify=True)
    except KeyError:
        raise CorruptEntry(f"{cache.root}: input entry {ref.stage}/{ref.key} is no longer in the cache (deleted, "
                           f"or lost by the store); re-run to recompute it") from None
