"""Dirt: each free cell grows dirt by a saturating, convex-at-first function of the time since it
was last cleaned, and drops to zero when cleaned. Stored as the tick of the last cleaning."""

from __future__ import annotations

import math

import numpy as np

from worldsim.portable_math import expm1_array


def dirt_curve(age: np.ndarray | float, d_max: float, tau_c: float) -> np.ndarray:
    """d(tau) = d_max * (1 - exp(-(tau / tau_c)^2))."""
    age = np.asarray(age, dtype=np.float64)
    a = age / tau_c
    return d_max * -expm1_array(-(a * a))


def periodic_mean_dirt(interval: float, d_max: float, tau_c: float) -> float:
    """Mean dirt of a cell cleaned exactly every `interval` steps (time average over one period)."""
    if interval <= 0:
        return 0.0
    ages = np.arange(int(math.ceil(interval)), dtype=np.float64)
    return float(dirt_curve(ages, d_max, tau_c).mean())


def interval_for_dirt(mean_dirt: float, d_max: float, tau_c: float) -> float:
    """The cleaning period whose periodic mean dirt equals `mean_dirt` (bisection), the paper's
    way of turning a dirt level into "every cell is explored every N steps". No level (nan: a run stopped
    before its first tick) has no period: every comparison below is false for nan, which made it 1.0."""
    if math.isnan(mean_dirt):
        return math.nan
    lo, hi = 1.0, 20.0 * tau_c
    if mean_dirt >= periodic_mean_dirt(hi, d_max, tau_c):
        return math.inf
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if periodic_mean_dirt(mid, d_max, tau_c) < mean_dirt:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class DirtField:
    """Dirt of the free cells, indexed 0..cells-1 (walls carry no dirt)."""

    def __init__(self, cells: int, d_max: float, tau_c: float, initial_age_max: int, rng: np.random.Generator):
        self.d_max, self.tau_c = d_max, tau_c
        # Past this age the curve equals d_max in float64: a lookup table replaces exp on the hot path.
        self.cap = int(math.ceil(6.2 * tau_c))
        self.table = dirt_curve(np.arange(self.cap + 1), d_max, tau_c)
        # The run starts dirty: every cell as if last cleaned up to initial_age_max steps ago.
        self.last_clean = -rng.integers(0, initial_age_max + 1, size=cells).astype(np.int64)
        self.cleaned_ever = np.zeros(cells, dtype=bool)
        self._ages = np.empty(cells, dtype=np.int64)

    def levels(self, tick: int) -> np.ndarray:
        """Dirt of every cell at `tick`."""
        np.subtract(tick, self.last_clean, out=self._ages)
        np.minimum(self._ages, self.cap, out=self._ages)
        return self.table[self._ages]

    def at(self, cells: np.ndarray, tick: int) -> np.ndarray:
        ages = np.minimum(tick - self.last_clean[cells], self.cap)
        return self.table[ages]

    def clean(self, cells: np.ndarray, tick: int) -> np.ndarray:
        """Clean `cells` (distinct) at `tick`; returns the previous cleaning tick of each."""
        previous = self.last_clean[cells].copy()
        self.last_clean[cells] = tick
        return previous
