"""argparse types for the command line's numbers: a user's bad value is one clear line (exit
status 2), never a run that quietly does something else (a negative deadline, a NaN tick rate)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def _int(text: str, what: str = "an integer") -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be at least 1")
    return value


def non_negative_int(text: str) -> int:
    """For counts where 0 means never (checkpoints, saves)."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} must be 0 or more")
    return value


def folder_path(text: str) -> Path:
    """A folder to write into: an empty one (`--out "$OUT"`, the variable unset) was Path(""), the current folder,
    whose summary.json, metrics.csv and other files of a run's names a run then cleared and wrote over."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty folder name (give a folder, or leave the flag out)")
    return Path(text)


def seed(text: str) -> int:
    value = _int(text, "an integer seed")
    if value < 0:
        raise argparse.ArgumentTypeError("the seed must be a non-negative integer")
    return value


def positive_float(text: str) -> float:
    """Seconds, rates: finite and above 0."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text} must be above 0")
    return value


MAX_INTERVAL = 3600.0  # s between two views of swarm watch at most: an hour is a view no one waits for
MIN_INTERVAL = 0.05  # s at least: 20 redraws a second is past what an eye reads; at 1e-7 watch spun a core redrawing


def refresh_interval(text: str) -> float:
    """swarm watch --interval: MIN_INTERVAL to MAX_INTERVAL (at 1e300 it died in time.sleep with a traceback)."""
    value = positive_float(text)
    if value < MIN_INTERVAL:
        raise argparse.ArgumentTypeError(f"{text} is below {MIN_INTERVAL} s (20 views a second)")
    if value > MAX_INTERVAL:
        raise argparse.ArgumentTypeError(f"{text} is above {MAX_INTERVAL:.0f} s (an hour)")
    return value


# ticks a second real time is asked for at most: lockstep, which waits for every act and no more, ran about 1,200
# ticks a second with 2 robots on loopback and 400 with 20; above this every act misses its tick
MAX_TICK_HZ = 1000.0


def tick_rate(text: str) -> float:
    """--tick-hz: above 0, and a rate a world can keep (at 1e9 it ran free and every act missed its tick)."""
    value = positive_float(text)
    if value > MAX_TICK_HZ:
        raise argparse.ArgumentTypeError(f"{text} is above {MAX_TICK_HZ:.0f} ticks a second, faster than robots "
                                         "answer (without --tick-hz, lockstep runs as fast as they do)")
    return value


def non_negative_float(text: str) -> float:
    """Intervals where 0 means never."""
    value = _float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text} must be 0 or more")
    return value


def swarm_name(text: str) -> str:
    """The swarm's key chunk, asico/<swarm>/: refused here rather than in every process it would reach."""
    from swarm.wire import Keys

    try:
        Keys(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text
