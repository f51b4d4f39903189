"""The recorder's tables and figures, driven with robots a test makes up (no brains): which ticks get a
metrics row, what a row's deaths count, lineage.csv's order and the two-task figures of the summary."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.recorder import Recorder, RobotsView, write_lineage
from swarm.stats import MIN_TOOL_GROUP
from worldsim.scenario import TOOL_SWEEP, TOOL_VACUUM, load_scenario
from worldsim.world import World

GENOMES = Genomes(GenomeLayout())


def robots(sweep: int, vacuum: int, deaths: int = 0, updates: int = 0) -> RobotsView:
    """`sweep` + `vacuum` robots of one genome, with those tools; `deaths` and `updates` so far in the run."""
    n = sweep + vacuum
    return RobotsView(genome=np.tile(GENOMES.random(np.random.default_rng(1)), (n, 1)), utility=np.ones(n),
                      energy=np.full(n, 300.0), tool=np.array([TOOL_SWEEP] * sweep + [TOOL_VACUUM] * vacuum),
                      deaths=deaths, embryo_updates=updates)


def record(scenario: str, steps: int, log_every: int, view: Callable[[int], RobotsView]) -> tuple[Recorder, dict]:
    """Run a 2-body world for `steps` ticks; `view(n)` gives the robots at the n-th metrics row (from 0)."""
    world = World(load_scenario(scenario).with_overrides(robots=2), seed=1)
    rec = Recorder(None, world, steps, log_every, {}, GENOMES)
    for index in range(steps):
        world.step(np.zeros(world.n), np.ones(world.n, dtype=np.int64))
        rec.record_tick(index)
        if rec.wants_interval(index):
            rec.record_interval(index, view(len(rec.rows)))
    return rec, rec.finish(view(len(rec.rows)))


def test_the_last_partial_interval_gets_a_metrics_row_at_the_runs_last_tick() -> None:
    rec, summary = record("clean", 250, 100, lambda _: robots(1, 1))
    assert [r["tick"] for r in rec.rows] == [100, 200, 250] and summary["steps_run"] == 250
    assert rec.rows[-1]["total_dirt"] == rec.trace[249]


def test_a_rows_deaths_and_embryo_updates_are_those_of_its_interval_and_sum_to_the_runs() -> None:
    so_far = [(3, 10), (7, 10), (12, 15)]  # the robots' counts since the start, at each row
    rec, summary = record("clean", 300, 100, lambda n: robots(1, 1, *so_far[min(n, 2)]))
    assert [(r["deaths"], r["embryo_updates"]) for r in rec.rows] == [(3, 10), (4, 0), (5, 5)]
    assert sum(r["deaths"] for r in rec.rows) == summary["deaths"] == 12


def test_lineage_csv_is_in_order_of_tick_then_robot_index(tmp_path: Path) -> None:
    births = [(50, 3, 2, "r3.1", "r1.0"), (10, 10, 1, "r10.0", "r2.0"), (50, 1, 1, "r1.0", "r3.1"),
              (10, 2, 1, "r2.0", "r10.0")]
    write_lineage(tmp_path / "lineage.csv", births)
    rows = list(csv.reader((tmp_path / "lineage.csv").read_text().splitlines()))
    assert rows[0] == ["tick", "robot", "generation", "parent_a", "parent_b"]
    assert [(int(t), int(r)) for t, r, *_ in rows[1:]] == [(10, 2), (10, 10), (50, 1), (50, 3)]


def test_the_split_tick_is_the_first_row_from_which_each_tool_has_min_tool_group_robots_for_good() -> None:
    """A row with no robot reporting says nothing of the tools and is skipped; one with a tool on fewer than
    MIN_TOOL_GROUP robots undoes the split. The tick is the summary's own `split_tick`."""
    least = MIN_TOOL_GROUP
    views = [robots(least, least), robots(least - 1, 9), robots(least, 9), robots(0, 0), robots(9, least)]
    rec, summary = record("two-zones-separate", 500, 100, lambda n: views[min(n, 4)])
    assert [(r["robots_sweep"], r["robots_vacuum"]) for r in rec.rows] == [
        (least, least), (least - 1, 9), (least, 9), (None, None), (9, least)]
    assert summary["split_tick"] == 300 and summary["tool_counts"] == {"sweep": 9, "vacuum": least}
    _, undone = record("two-zones-separate", 200, 100, lambda n: robots(least, least - n))
    assert undone["split_tick"] is None  # divided at 100, not at the end
    one, one_task = record("clean", 200, 100, lambda _: robots(least, least))
    assert "split_tick" not in one_task and "tool_counts" not in one_task
    assert all(r["robots_sweep"] is None and r["robots_vacuum"] is None for r in one.rows)


def test_a_run_stopped_before_its_first_tick_has_no_dirt_equivalent_interval() -> None:
    """With no tick run the steady dirt is null, but its dirt-equivalent interval came out as 1.0 steps (the
    bisection's floor, every comparison of nan being false): a run stopped while its first tick compiled the
    world's kernels wrote a cleaning period it never measured."""
    world = World(load_scenario("clean").with_overrides(robots=2), seed=1)
    summary = Recorder(None, world, 50, 10, {}, GENOMES).finish(robots(2, 0), ran=0)
    assert summary["steady_dirt_per_cell"] is None and summary["dirt_equivalent_interval"] is None


def test_steps_per_second_counts_from_the_end_of_the_first_tick(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first tick also loads the compiled kernels (0.1-0.3 s): counted in, a sweep worker's first seed showed
    2-3 times slower than the others. A clock scripted here: a first tick of 10 s, then 1 s a tick."""
    from swarm.engine import Embedded, robots_view
    from swarm.recorder import Recorder

    clock = [0.0]
    monkeypatch.setattr("swarm.recorder.time", SimpleNamespace(perf_counter=lambda: clock[0]))
    sim = Embedded(load_scenario("clean").with_overrides(robots=3), BrainParams(), 1)
    rec = Recorder(None, sim.world, 3, 100, {}, sim.brains.genomes)
    rec.begin(robots_view(sim.brains))
    for index, took in enumerate((10.0, 1.0, 1.0)):
        sim.step()
        clock[0] += took
        rec.record_tick(index)
    summary = rec.finish(robots_view(sim.brains), ran=3)
    assert summary["steps_per_second"] == 1.0 and summary["wall_seconds"] == 12.0  # was 3 ticks in 12 s: 0.25
