"""A frame's genome queries to the peers it met, in flight with no thread waiting on them.

The frame's work is split in two: asking (on the thread the frame came in on), and the rest (judge,
step, act) on whichever transport thread delivers the last query's answer or end. No thread blocks and no
thread is woken only to carry on; on a loaded 2-core machine each such hop on a tick's critical
path cost a wait in the run queue. A watchdog can force a meeting whose ends never came.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any


class Meeting:
    def __init__(self, frame: Any, peers: list[str], on_done: Callable[[Meeting], None]):
        self.frame, self.peers = frame, list(peers)
        self.heard = [False] * len(self.peers)  # any reply at all to query i (set on transport threads)
        self.answers: list[Any] = [None] * len(self.peers)  # each peer's checked state, once it came
        self.started = time.monotonic()
        self.finished = False
        self._ended = [False] * len(self.peers)
        self._lock = threading.Lock()
        self._on_done = on_done

    def answer(self, i: int, state: Any) -> bool:
        """Peer i's state came (checked by the caller): kept if it is the first and the meeting is on."""
        with self._lock:
            if self.finished or self._ended[i] or self.answers[i] is not None:
                return False
            self.answers[i] = state
            return True

    def end(self, i: int) -> None:
        """Query i ended (answered, failed or timed out; only its first end counts); the last one
        carries the frame on."""
        with self._lock:
            if self._ended[i]:
                return
            self._ended[i] = True
            if not all(self._ended) or self.finished:
                return
            self.finished = True
        self._on_done(self)

    def force(self) -> bool:
        """Carry on with what has come so far, unless the meeting ended already (False then)."""
        with self._lock:
            if self.finished:
                return False
            self.finished = True
        self._on_done(self)
        return True

    def overdue(self, seconds: float) -> bool:
        return not self.finished and time.monotonic() - self.started > seconds
