"""What a run is (swarm.runconfig), how its flags fit together (swarm.runargs) and how far it got (swarm.run_end)."""

import json
from pathlib import Path

import pytest

from swarm import runconfig
from swarm.params import BrainParams
from swarm.run_end import ticks_done
from swarm.runargs import fit_zone_switch
from swarm.runconfig import RunSpec, load_run_config
from worldsim.scenario import load_scenario


def spec(**kw: int) -> RunSpec:
    return RunSpec(load_scenario("clean"), BrainParams(), seed=kw.get("seed", 1), steps=kw.get("steps", 200),
                   log_every=kw.get("log_every", 100))


def test_the_run_id_changes_with_the_trace_version(monkeypatch: pytest.MonkeyPatch) -> None:
    """States saved by code of another trace version are another run's: a resume must not take them."""
    before = spec().run_id
    assert spec().run_id == before  # the same run, the same id
    monkeypatch.setattr(runconfig, "TRACE_VERSION", runconfig.TRACE_VERSION + 1)
    assert spec().run_id != before


def test_a_run_config_file_gives_its_own_log_every(tmp_path: Path) -> None:
    path = tmp_path / "config.json"
    path.write_text(json.dumps(spec(log_every=7).to_config("distributed")))
    loaded = load_run_config(path)
    assert loaded.log_every == 7
    assert loaded.run_id == spec(log_every=7).run_id  # and the same run (log_every is no part of its id)


def test_a_run_config_without_log_every_takes_the_default(tmp_path: Path) -> None:
    config = spec().to_config("distributed")
    del config["log_every"]
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config))
    assert load_run_config(path).log_every == 100


@pytest.mark.parametrize("switch_at,steps,expected", [
    (100, 100, 50),  # at the very end: it would never happen, so it comes at half the run
    (150, 100, 50),
    (99, 100, 99),  # within the run: kept
    (-1, 100, -1),  # no switch: kept
])
def test_the_zone_switch_moves_to_half_the_run_when_it_would_not_come_within_it(
        switch_at: int, steps: int, expected: int) -> None:
    scenario = load_scenario("clean").with_overrides(zone_switch_at=switch_at)
    assert fit_zone_switch(scenario, steps).zone_switch_at == expected


def test_ticks_done_is_the_tick_of_the_last_row_of_metrics_csv(tmp_path: Path) -> None:
    (tmp_path / "metrics.csv").write_text("tick,total_dirt,dirt_per_cell\n10,5,0.1\n20,4,0.08\n")
    assert ticks_done(tmp_path) == 20


def test_ticks_done_is_0_before_the_first_row_or_without_a_file(tmp_path: Path) -> None:
    assert ticks_done(tmp_path) == 0
    (tmp_path / "metrics.csv").write_text("tick,total_dirt,dirt_per_cell\n")
    assert ticks_done(tmp_path) == 0
