"""The gate a robot's frames pass while it checks the world's run.

A robot asks the world's `run` each time the world's token appears; until the answer (or the query's
end) its frames wait, so a robot of another run never acts on a frame that came before the answer.
The gate closes on the receive thread that brings the token, before the hop to the event loop that
sends the query: the world's first frame comes right behind its token, on the same link. Frames
wait in the robot's inbox for its frame thread, which blocks here; a receive thread never does, as
the answer comes on one. The answer also gives the world's status interval, which a robot takes.
"""

from __future__ import annotations

import json
import threading
import time

from swarm.runconfig import log_every_of


class RunGate:
    """Open, or closed for the latest of a numbered series of checks: only that check's end opens it,
    and once stopped it stays open (a frame thread waiting here must see the stop)."""

    def __init__(self, open_: bool):
        self._open = threading.Event()
        if open_:
            self._open.set()
        self._lock = threading.Lock()  # a check's number, the gate and the stop change together
        self._check = 0
        self._since = 0.0  # when the latest check closed the gate (time.monotonic)
        self._pending = False  # a check holds the gate (closed from the start, it waits for the world's first)
        self._stopped = False

    def hold(self) -> int | None:
        """Close the gate for a new check; its number, or None once stopped."""
        with self._lock:
            if self._stopped:
                return None
            self._check += 1
            self._since, self._pending = time.monotonic(), True
            self._open.clear()
            return self._check

    def let_by(self, check: int) -> None:
        """Check `check` ended: open the gate unless a newer check holds it."""
        with self._lock:
            if check == self._check:
                self._open.set()
                self._pending = False

    def stop(self) -> None:
        with self._lock:
            self._stopped = True
            self._open.set()

    def overdue(self, seconds: float) -> int | None:
        """The check that has held the gate for over `seconds`, if one has (not a gate closed until the world's
        first token: frames before it are held however long that takes)."""
        with self._lock:
            if self._pending and not self._open.is_set() and time.monotonic() - self._since > seconds:
                return self._check
            return None

    def is_open(self) -> bool:
        return self._open.is_set()

    def wait(self) -> None:
        self._open.wait()


def worlds_log_every(config: str) -> int | None:
    """The status interval in the config of a world's `run` answer, if it gives a good one. A split run's
    parts may be given different `--log-every`s, which the run id leaves out: a robot takes the world's,
    so that its status rows fall on the world's metrics rows."""
    try:
        return log_every_of(json.loads(config))
    except ValueError:
        return None
