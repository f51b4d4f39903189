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


def test_sweep_json_names_the_configuration_its_figures_are_of(tmp_path: Path) -> None:
    """sweep.json named the scenario, policy and steps but not the robot count, the brain parameters or the
    metrics interval: a sweep of 3 robots read alone passed for one of the scenario's 20."""
    import json

    params = BrainParams().with_overrides(mutation_rate=0.2)
    sweep_module.sweep(load_scenario("clean").with_overrides(robots=3), params, [1], 30, tmp_path / "sweep", jobs=1,
                       log_every=10)
    agg = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    config = json.loads((tmp_path / "sweep" / "seed-1" / "config.json").read_text())
    assert agg["robots"] == 3 and agg["log_every"] == 10 and agg["steps"] == 30
    assert agg["brain"] == config["brain"] and agg["brain"]["mutation_rate"] == 0.2
    assert agg["trace_version"] == config["trace_version"]


def test_a_sweeps_figures_are_plain_numbers() -> None:
    """steps_to_stable's mean printed as 2.926e+04."""
    assert _figure(29260.4) == "29260" and _figure(12.3456) == "12.35" and _figure(0.5, 3) == "0.5"
