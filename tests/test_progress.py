"""The terminal progress bar: a summary printed after it starts a line of its own."""

import io
import sys

import pytest

from swarm.progress import ProgressBar


def test_a_bar_that_stopped_short_of_its_total_ends_its_line_on_close_and_only_once() -> None:
    out = io.StringIO()
    bar = ProgressBar("run clean", enabled=True, stream=out)
    bar(1200, 1500, {})  # `swarm run` samples metrics.csv once a second: its last sample may be short
    assert not out.getvalue().endswith("\n")
    bar.close()
    bar.close()
    assert out.getvalue().endswith("\n") and not out.getvalue().endswith("\n\n")


def test_a_finished_bar_has_ended_its_line_already_and_a_silent_one_writes_nothing() -> None:
    out = io.StringIO()
    bar = ProgressBar("sim", enabled=True, stream=out)
    bar(10, 10, {})
    bar.close()
    assert out.getvalue().count("\n") == 1
    quiet = io.StringIO()
    silent = ProgressBar("sim", enabled=False, stream=quiet)
    silent(5, 10, {})
    silent.close()
    assert quiet.getvalue() == ""


def test_the_rate_counts_from_the_first_tick_not_from_start_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """`swarm run` starts its processes for seconds before a tick: the bar's rate must not count them."""
    clock = iter([0.0, 10.0, 11.0])  # the bar made at 0; the first tick seen 10 s later; 500 more 1 s after
    monkeypatch.setattr("swarm.progress.time.perf_counter", lambda: next(clock))
    out = io.StringIO()
    bar = ProgressBar("run clean", enabled=True, stream=out)
    bar(100, 2000, {})
    bar(600, 2000, {})
    assert "    500 steps/s" in out.getvalue().split("\r")[-1]


def test_a_bar_writes_to_stderr_as_it_is_when_made_not_as_it_was_at_import(monkeypatch: pytest.MonkeyPatch) -> None:
    """The default stream was bound at import: under pytest one test's capture, closed by the time a later test made
    a bar (`ValueError: I/O operation on closed file` in a test that only ran `swarm run --resume`)."""
    now = io.StringIO()
    monkeypatch.setattr(sys, "stderr", now)
    ProgressBar("sim clean", enabled=True)(5, 10)
    assert "sim clean [" in now.getvalue() and "5/10" in now.getvalue()
