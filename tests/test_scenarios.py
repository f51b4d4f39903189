from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm.engine import simulate
from swarm.params import BrainParams
from swarm.recorder import recovery_steps
from worldsim.scenario import ZONE_SWEEP, ZONE_VACUUM, Rect, ScenarioError, list_scenarios, load_scenario
from worldsim.world import World


@pytest.mark.parametrize("name", list_scenarios())
def test_every_shipped_scenario_loads_and_steps(name: str) -> None:
    s = load_scenario(name)
    w = World(s, seed=1)
    w.step(np.zeros(w.n), np.ones(w.n, dtype=np.int64))
    assert w.tick == 1 and w.n == s.robots == 20


def test_the_two_task_worlds_have_both_zones_and_the_separate_one_a_door() -> None:
    sep, adj = load_scenario("two-zones-separate"), load_scenario("two-zones-adjacent")
    for s in (sep, adj):
        zones = World(s, 1).zone_of_free
        assert (zones == ZONE_SWEEP).sum() > 600 and (zones == ZONE_VACUUM).sum() > 600
    assert World(sep, 1).cells == 1584 - 2 * 32  # a two-cell wall with a 4-cell door
    assert World(adj, 1).cells == 1584


def test_zones_swap_at_the_switch_tick() -> None:
    s = load_scenario("zone-switch").with_overrides(zone_switch_at=3)
    w = World(s, 1)
    before = w.zone_of_free.copy()
    for _ in range(3):
        w.step(np.zeros(w.n), np.ones(w.n, dtype=np.int64))
    assert np.array_equal(w.zone_of_free[before == ZONE_SWEEP], np.full((before == ZONE_SWEEP).sum(), ZONE_VACUUM))


def test_a_two_task_summary_has_tool_counts_and_per_zone_dirt() -> None:
    s = load_scenario("zone-switch").with_overrides(zone_switch_at=500)
    summary = simulate(s, BrainParams(), seed=2, steps=1000)
    assert sum(summary["tool_counts"].values()) == 20
    assert summary["steady_dirt_sweep_per_cell"] > 0 and summary["steady_dirt_vacuum_per_cell"] > 0
    assert "recovery_steps" in summary


def test_metrics_count_each_tools_robots_and_the_summary_says_when_they_split(tmp_path: Path) -> None:
    import csv

    from swarm.stats import halved_tick, split_tick

    summary = simulate(load_scenario("two-zones-separate"), BrainParams(affinity=False), seed=3, steps=3000,
                       out=tmp_path / "two")
    rows = list(csv.DictReader((tmp_path / "two" / "metrics.csv").read_text().splitlines()))
    tools = [(int(r["tick"]), int(r["robots_sweep"]), int(r["robots_vacuum"])) for r in rows]
    assert len(tools) == 30 and all(a + b == 20 for _, a, b in tools)
    assert tools[-1][1:] == (summary["tool_counts"]["sweep"], summary["tool_counts"]["vacuum"])
    assert summary["split_tick"] == split_tick(tools)
    zones = [(int(r["tick"]), float(r["dirt_sweep"]), float(r["dirt_vacuum"])) for r in rows]
    assert summary["zones_halved_tick"] == halved_tick(zones) and summary["zones_halved_tick"] is not None
    one = simulate(load_scenario("clean"), BrainParams(), seed=3, steps=200, out=tmp_path / "one")
    rows = list(csv.DictReader((tmp_path / "one" / "metrics.csv").read_text().splitlines()))
    assert {r["robots_sweep"] for r in rows} == {""} and "split_tick" not in one


def test_recovery_is_the_time_back_to_the_level_before_the_switch() -> None:
    trace = np.concatenate([np.full(1000, 100.0), np.linspace(100, 300, 200), np.linspace(300, 100, 800),
                            np.full(2000, 100.0)])
    r = recovery_steps(trace, 1000)
    assert 800 < r < 1500  # the dirt is back near 110 at about 1000 + 200 + 720; the average lags a little
    assert recovery_steps(np.concatenate([np.full(1000, 100.0), np.full(1000, 300.0)]), 1000) is None
    assert recovery_steps(np.full(3000, 100.0), 1000) == 0


def test_a_scenario_files_errors_name_the_file_whatever_name_it_gives_itself(tmp_path: Path) -> None:
    """One scenario's errors said 'bad4' (the file) and another's 'x' (the name inside): the file is what to fix."""
    import pytest

    from worldsim.scenario import ScenarioError, load_scenario

    for body, what in (('name = "x"\nwidth = -3\n', "arena -3x36"), ('name = "x"\nfoo = 1\n', "unknown scenario keys"),
                       ('name = "x"\nwidth = \n', "is not valid TOML")):
        path = tmp_path / "bad4.toml"
        path.write_text(body)
        with pytest.raises(ScenarioError, match=rf"^scenario file {path}(: | is not valid TOML).*") as err:
            load_scenario(str(path))
        assert what in str(err.value) and "'x'" not in str(err.value)


def test_a_scenario_path_that_is_no_text_file_is_one_error_line(tmp_path: Path) -> None:
    """A binary .toml file was a UnicodeDecodeError traceback, an existing file of another name 'no scenario file'."""
    from worldsim.scenario import ScenarioError, load_scenario

    (tmp_path / "bin.toml").write_bytes(b"\xfa\x00\x81 width = 44\n")
    (tmp_path / "folder.toml").mkdir()
    (tmp_path / "clean.txt").write_text("width = 44\n")
    for path, message in ((tmp_path / "bin.toml", "is not valid TOML: not UTF-8 text (byte 0)"),
                          (tmp_path / "folder.toml", ": cannot read it (Is a directory)"),
                          (tmp_path / "clean.txt", ": not a .toml file")):
        with pytest.raises(ScenarioError, match=r"^scenario file ") as err:
            load_scenario(str(path))
        assert f"{path}{message}" in str(err.value) or f"{path} {message}" in str(err.value)


@pytest.mark.parametrize("changes, message", [
    ({"radius": 0.5}, "radius must be in (0, 0.5) cells"),
    ({"radius": 0.0}, "radius must be in (0, 0.5) cells"),
    ({"robots": 44 * 36 // 2 + 1}, "793 robots do not fit in 1584 free cells (at most 792)"),
    ({"walls": (Rect(0, 0, 44, 35),), "robots": 23}, "23 robots do not fit in 44 free cells (at most 22)"),
    ({"width": 4.5}, "scenario field width must be an integer, got 4.5"),
    ({"width": 3}, "arena 3x36 must be between 4 and 4096 cells a side"),
    ({"sense_range": float("nan")}, "sense_range must be a finite number (got nan)"),
    ({"d_max": float("inf")}, "d_max must be a finite number (got inf)"),
    ({"meet_range": -1.0}, "meet_range must not be negative (got -1.0)"),
    ({"tau_c": 1e308}, "tau_c must be at most 1000000 steps"),
    ({"initial_age_max": -5}, "initial_age_max must be from 0 to 1,000,000,000 steps (got -5)"),
])
def test_a_scenario_out_of_its_bounds_is_refused_with_the_reason(changes: dict[str, Any], message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario("clean").with_overrides(**changes)
    assert message in str(err.value)


def test_a_scenario_at_its_bounds_is_taken() -> None:
    s = load_scenario("clean")
    assert s.with_overrides(radius=0.49, robots=792, width=44.0).robots == 792
    assert s.with_overrides(walls=(Rect(0, 0, 44, 35),), robots=22).robots == 22


@pytest.mark.parametrize("kinds, two_task", [(("vacuum",), True), (("sweep",), True), (("any",), False), ((), False),
                                             (("sweep", "vacuum"), True)])
def test_a_world_with_a_sweep_or_a_vacuum_zone_is_a_two_task_world(kinds: tuple[str, ...], two_task: bool) -> None:
    zones = tuple(Rect(0, 10 * i, 44, 10 * i + 10, kind) for i, kind in enumerate(kinds))
    assert load_scenario("clean").with_overrides(zones=zones).two_task is two_task


@pytest.mark.parametrize("body, message", [("zones = 5\n", "zones must be an array of tables ([[zones]]), got 5"),
                                           ("walls = {x0 = 1}\n", "walls must be an array of tables ([[walls]])"),
                                           ("brain = 5\n", "brain must be a table ([brain]), got 5")])
def test_a_scenario_files_zones_walls_and_brain_of_another_shape_are_named(tmp_path: Path, body: str,
                                                                           message: str) -> None:
    """`zones = 5` or `brain = 5` in a scenario file was a TypeError traceback (a number iterated)."""
    path = tmp_path / "odd.toml"
    path.write_text(body)
    with pytest.raises(ScenarioError, match=rf"^scenario file {path}: ") as err:
        load_scenario(str(path))
    assert message in str(err.value)


def test_out_of_range_world_numbers_in_a_scenario_file_are_one_line_not_a_crash_or_a_quiet_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """tau_c = 1e308 was an OverflowError traceback, initial_age_max = -5 a ValueError one; meet_range = -1 ran as
    a range of 1 (the world squares it) and sense_range = nan as no sensing at all, without a word."""
    from swarm.cli import main

    for body in ("tau_c = 1e308\n", "initial_age_max = -5\n", "meet_range = -1.0\n", "sense_range = nan\n"):
        path = tmp_path / "odd.toml"
        path.write_text(body)
        assert main(["sim", "--scenario", str(path), "--robots", "2", "--steps", "5", "--quiet",
                     "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"swarm: error: scenario file {path}: ") and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()
