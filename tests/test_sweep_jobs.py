"""A sweep starts no worker it has no seed for, and its line's figures read as plain numbers."""

from pathlib import Path

import pytest

from swarm import sweep as sweep_module
from swarm.cli import _figure
from swarm.params import BrainParams
from worldsim.scenario import load_scenario


def test_a_sweep_of_fewer_seeds_than_jobs_starts_no_idle_worker(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """`--jobs 8` for one seed started eight workers, seven of them to load numba and sit idle: one seed runs here."""
    def no_pool(jobs: int) -> None:
        raise AssertionError(f"a pool of {jobs} workers for one seed")

    monkeypatch.setattr(sweep_module, "_start_pool", no_pool)
    agg = sweep_module.sweep(load_scenario("clean").with_overrides(robots=3), BrainParams(), [1], 50,
                             tmp_path / "sweep", jobs=8)
    assert (tmp_path / "sweep" / "seed-1" / "summary.json").exists() and agg


def test_a_sweeps_figures_are_plain_numbers() -> None:
    """steps_to_stable's mean printed as 2.926e+04."""
    assert _figure(29260.4) == "29260" and _figure(12.3456) == "12.35" and _figure(0.5, 3) == "0.5"
