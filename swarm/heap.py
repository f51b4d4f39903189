"""Giving the C heap's free memory back to the system, now and then (glibc's `malloc_trim`).

Why: glibc keeps memory that was freed in the middle of its heaps resident, and a node's Zenoh session frees
a lot of it. A robot that joins a 100-robot mesh late hears of every other peer from every peer at once
(one connect task per peer per gossip message, about 8,600 at once) and kept about 25 MB of that resident
once it was over: `malloc_trim` took such robots from 66 to 41 MB of anonymous memory. In a 20-robot run
it gives back 0.4-0.6 MB a robot, the slow creep of a long run. A trim costs about 0.1 ms when there is
little to give back (8 ms for 44 MB), so every TRIM_EVERY seconds is nothing beside a tick.

Where the C library has no `malloc_trim` (musl, macOS) this does nothing. No zenoh here; the node services
run `keep_trimmed` on their event loops.
"""

from __future__ import annotations

import asyncio
import ctypes
import os
from collections.abc import Callable

from swarm.supervisor import rss_mb

TRIM_EVERY = 10.0  # seconds; a late robot's join is over within about 10-20 s of its start


def _find_malloc_trim() -> Callable[[int], int] | None:
    try:
        libc = ctypes.CDLL(None)  # the C library this process already runs on
    except OSError:
        return None
    trim = getattr(libc, "malloc_trim", None)
    if trim is None:
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_MALLOC_TRIM = _find_malloc_trim()


def can_trim() -> bool:
    return _MALLOC_TRIM is not None


def trim() -> float | None:
    """Give the heap's free pages back; the MB of resident memory that went (0.0 or more), None where the
    C library cannot. The call releases the GIL (ctypes), so Python threads carry on meanwhile."""
    if _MALLOC_TRIM is None:
        return None
    before = rss_mb(os.getpid())
    _MALLOC_TRIM(0)
    after = rss_mb(os.getpid())
    return max(0.0, before - after) if before is not None and after is not None else 0.0


async def keep_trimmed(every: float = TRIM_EVERY, on_trim: Callable[[float], None] | None = None) -> None:
    """Trim every `every` seconds until cancelled; `on_trim` gets each trim's MB (for a node's counters)."""
    if not can_trim():
        return
    while True:
        await asyncio.sleep(every)
        freed = trim()
        if on_trim is not None and freed is not None:
            on_trim(freed)
