"""Run statistics: the per-interval table (a Logbook) and the numbers of summary.json."""

from __future__ import annotations

import hashlib
import math

import numpy as np

METRIC_COLUMNS = [
    "tick", "total_dirt", "dirt_per_cell", "utility_min", "utility_mean", "utility_max",
    "energy_mean", "deaths", "embryo_updates", "species", "dirt_sweep", "dirt_vacuum",
    "robots_sweep", "robots_vacuum",  # robots carrying each tool (two-task worlds; empty in one-task ones)
]
MIN_TOOL_GROUP = 3  # "two species" in a two-task world: each tool carried by at least this many robots


def trace_sha256(trace: np.ndarray) -> str:
    """SHA-256 of the per-tick total dirt as little-endian float64: the run's fingerprint."""
    return hashlib.sha256(np.ascontiguousarray(trace, dtype="<f8").tobytes()).hexdigest()


def steady_window_start(steps: int) -> int:
    """The last 20% of steps are the steady-state window."""
    return steps - max(1, steps // 5)


def trailing_mean(trace: np.ndarray, window: int) -> np.ndarray:
    """Element k is the mean of trace[k : k + window] (the average that ends at index k + window - 1)."""
    csum = np.concatenate([[0.0], np.cumsum(trace)])
    return (csum[window:] - csum[:-window]) / window


def steps_to_stable(trace: np.ndarray, steady: float, window: int = 500, tolerance: float = 0.10) -> int | None:
    """First tick after which the trailing `window`-step moving average of total dirt stays within
    `tolerance` of the steady value; None if it never settles."""
    n = trace.size
    w = max(1, min(window, n // 2))
    ma = trailing_mean(trace, w)  # ma[k] averages trace[k : k + w], ending at tick k + w
    outside = np.abs(ma - steady) > tolerance * abs(steady)
    if not outside.any():
        return w
    last = int(np.flatnonzero(outside)[-1])
    if last == ma.size - 1:
        return None
    return last + 1 + w


def split_tick(intervals: list[tuple[int, int, int]], least: int = MIN_TOOL_GROUP) -> int | None:
    """The tick of the first interval from which every interval, to the last, has each tool on at least
    `least` robots: when the population divided into two tool groups for good (the paper's separate
    world does "around simulation step 6000"). `intervals` holds (tick, sweep robots, vacuum robots)
    in tick order; None when the last interval is not divided."""
    split = None
    for tick, sweep, vacuum in intervals:
        if min(sweep, vacuum) >= least:
            split = tick if split is None else split
        else:
            split = None
    return split


def halved_tick(intervals: list[tuple[int, float, float]]) -> int | None:
    """The tick of the first interval at which both zones hold less than half the dirt they held at
    the first interval: when both tasks are being done (the paper's two dirt levels "decrease" once
    the population divides). `intervals` holds (tick, sweep-zone dirt, vacuum-zone dirt) in tick order."""
    if not intervals:
        return None
    _, sweep0, vacuum0 = intervals[0]
    return next((t for t, sweep, vacuum in intervals if sweep < sweep0 / 2 and vacuum < vacuum0 / 2), None)


def nan_stats(values: np.ndarray) -> tuple[float, float, float]:
    v = values[~np.isnan(values)]
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    return float(v.min()), float(v.mean()), float(v.max())
