"""Whether a process of this host still runs (for cleaning up after writers that were killed)."""

import os

__all__ = ["process_alive"]


def process_alive(pid: int) -> bool:
    """True if a process with this pid exists on this host (also when it belongs to another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
