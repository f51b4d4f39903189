"""A one-line progress bar on a terminal; silent in CI, when piped, or with --quiet."""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO


class ProgressBar:
    def __init__(self, label: str, enabled: bool | None = None, stream: TextIO | None = None):
        # sys.stderr as it is now, not as it was at import: a default argument kept the stream of whoever imported
        # this first (under pytest, one test's capture, closed by the next test that made a bar)
        self.label, self.stream = label, stream if stream is not None else sys.stderr
        if enabled is None:
            enabled = self.stream.isatty() and not os.environ.get("CI")
        self.enabled = enabled
        self._start = time.perf_counter()
        self._first: tuple[float, int] | None = None  # the first tick seen: the rate counts from it, not start-up
        self._open = False  # a bar line is on the terminal without its newline

    def __call__(self, done: int, total: int, row: dict[str, Any] | None = None) -> None:
        if not self.enabled:
            return
        frac = done / max(total, 1)
        now = time.perf_counter()
        if self._first is None and done > 0:
            self._first = (now, done)
        since, base = self._first or (self._start, 0)
        # steps/s from the first tick on, as the summary counts: a swarm run's processes start for seconds first
        if now > since and done > base:
            rate = (done - base) / (now - since)
        else:  # the first sample: nothing to count from yet but the start
            rate = done / (now - self._start) if now > self._start else 0.0
        eta = (total - done) / rate if rate > 0 else 0.0
        bar = "#" * int(frac * 30)
        extra = ""
        if row and "dirt_per_cell" in row:
            extra = f" dirt/cell {row['dirt_per_cell']:6.2f} species {row.get('species', '-')}"
        line = f"{self.label} [{bar:<30}] {done}/{total}{extra} {rate:7.0f} steps/s eta {eta:4.0f}s"
        self.stream.write(f"\r{line}\x1b[K")  # erase what a longer previous line left
        self._open = done < total
        if not self._open:
            self.stream.write("\n")
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line, so what is printed next (a summary, an error) starts a line of its own: a
        bar fed once a second from a file may stop short of its total."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False
