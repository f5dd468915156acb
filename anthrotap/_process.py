"""Process helpers: whether a process of this host still runs (cleaning up after killed writers),
and how many threads a stage may use."""

import os

__all__ = ["process_alive", "worker_threads", "THREADS_ENV"]


def process_alive(pid: int) -> bool:
    """True if a process with this pid exists on this host (also when it belongs to another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: Environment variable that caps the threads one video's stages use (set per Dask worker).
THREADS_ENV = "ANTHROTAP_THREADS"


def worker_threads() -> int:
    """Threads a stage may use: ``ANTHROTAP_THREADS`` if set, else every core. Results never
    depend on it, so it is not part of any stage's settings (nor of cache keys)."""
    value = os.environ.get(THREADS_ENV, "")
    if value.isdigit() and int(value) > 0:
        return int(value)
    return os.cpu_count() or 1
