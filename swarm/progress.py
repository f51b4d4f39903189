"""A one-line progress bar on a terminal; silent in CI, when piped, or with --quiet."""

from __future__ import annotations

import os
import sys
import time
from typing import Any, TextIO


class ProgressBar:
    def __init__(self, label: str, enabled: bool | None = None, stream: TextIO = sys.stderr):
        self.label, self.stream = label, stream
        if enabled is None:
            enabled = stream.isatty() and not os.environ.get("CI")
        self.enabled = enabled
        self._start = time.perf_counter()
        self._open = False  # a bar line is on the terminal without its newline

    def __call__(self, done: int, total: int, row: dict[str, Any] | None = None) -> None:
        if not self.enabled:
            return
        frac = done / max(total, 1)
        elapsed = time.perf_counter() - self._start
        rate = done / elapsed if elapsed > 0 else 0.0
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
