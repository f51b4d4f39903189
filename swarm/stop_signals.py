"""SIGTERM and SIGHUP (what systemd, kill and a closed terminal send) turned into an exception that unwinds
like Ctrl-C, for the commands that start processes of their own and must stop them on the way out: a
default SIGTERM kills the parent outright and leaves its children running (swarm sweep's workers; swarm
chaos's swarm, in a session of its own, for ever)."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)  # what systemd, kill and a closed terminal send


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP: unwinds like Ctrl-C (cli.main prints it in one line, with status 128 + signum)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def say_stopped(stop: KeyboardInterrupt) -> int:
    """The one line a stop ends a command with (Ctrl-C, or Stopped), and its exit status: 128 + the signal."""
    print(f"swarm: {str(stop) or 'interrupted'}", file=sys.stderr)
    return 128 + getattr(stop, "signum", signal.SIGINT)


def _raise_stopped(signum: int, _frame: Any) -> None:
    for sig in STOP_SIGNALS:  # a second signal must not interrupt the clean-up
        signal.signal(sig, signal.SIG_IGN)
    raise Stopped(signum)


@contextmanager
def stop_signals_interrupt() -> Iterator[None]:
    """While the block runs, SIGTERM/SIGHUP raise Stopped instead of killing the process outright."""
    if threading.current_thread() is not threading.main_thread():  # signal handlers live in the main thread
        yield
        return
    old = {sig: signal.signal(sig, _raise_stopped) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
