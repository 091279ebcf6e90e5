"""The server process's resources: file descriptors checked against ``max_connections``, memory
reclaimed after bursts of connections (a full collection, then glibc's ``malloc_trim``)."""

from __future__ import annotations

import gc
import logging
from collections.abc import Callable

log = logging.getLogger("livevln.server")


def reclaim(trim: Callable[[int], object] | None) -> None:
    """Free the cycles left behind, then hand the heap's free pages back (glibc)."""
    gc.collect()
    if trim is not None:
        trim(0)


def malloc_trim() -> Callable[[int], object] | None:
    """glibc's malloc_trim, or None (another C library, another system)."""
    try:
        import ctypes

        trim = getattr(ctypes.CDLL(None), "malloc_trim", None)
    except (ImportError, OSError, TypeError):
        return None
    return trim if callable(trim) else None


def check_descriptors(max_connections: int) -> None:
    """Warn when max_connections leaves few descriptors under the process's limit."""
    try:
        import resource
    except ImportError:  # not a POSIX system
        return
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and max_connections + 64 > soft:
        log.warning("max_connections=%d leaves fewer than 64 of the %d file descriptors this "
                    "process may open (ulimit -n): accept() may run out; sessions already open "
                    "are served, new ones wait", max_connections, soft)
