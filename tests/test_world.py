import math
from typing import Any

import numpy as np
import pytest

from worldsim.scenario import ZONE_ANY, ZONE_SWEEP, ZONE_VACUUM, Rect, Scenario, load_scenario
from worldsim.world import World


def world_with(poses: list[tuple[float, float, float]], scenario: Scenario | None = None, **overrides: Any) -> World:
    s = scenario or load_scenario("clean")
    s = s.with_overrides(robots=len(poses), **overrides)
    w = World(s, seed=3)
    pos = np.array([[p[0], p[1]] for p in poses], dtype=float)
    heading = np.array([p[2] for p in poses], dtype=float)
    w.set_bodies(pos, heading)
    return w


def test_a_move_into_the_arena_wall_does_not_happen_and_sets_the_collision_flag() -> None:
    w = world_with([(0.6, 10.5, math.pi), (20.5, 10.5, 0.0)])
    w.step(np.zeros(2), np.ones(2, dtype=int))
    assert w.collision.tolist() == [True, False]
    assert w.pos[0].tolist() == [0.6, 10.5]
    assert w.pos[1, 0] == pytest.approx(21.5)


def test_a_move_into_a_wall_cell_is_refused() -> None:
    s = load_scenario("clean").with_overrides(walls=(Rect(11, 0, 12, 36),))
    w = world_with([(10.5, 5.5, 0.0)], scenario=s)
    w.step(np.zeros(1), np.ones(1, dtype=int))
    assert w.collision[0] and w.pos[0, 0] == 10.5
    assert w.cells == 44 * 36 - 36


def test_two_robots_moving_into_each_other_both_stop() -> None:
    w = world_with([(10.5, 10.5, 0.0), (12.0, 10.5, math.pi), (30.5, 30.5, 0.0)])
    w.step(np.zeros(3), np.ones(3, dtype=int))
    assert w.collision.tolist() == [True, True, False]
    d = np.hypot(*(w.pos[0] - w.pos[1]))
    assert d >= 2 * w.scenario.radius


def test_no_two_bodies_ever_overlap_on_a_crowded_run() -> None:
    w = World(load_scenario("clean").with_overrides(robots=200), seed=5)
    rng = np.random.default_rng(0)
    for _ in range(200):
        w.step(rng.uniform(-1, 1, w.n), np.ones(w.n, dtype=int))
        d = np.hypot(w.pos[:, None, 0] - w.pos[None, :, 0], w.pos[:, None, 1] - w.pos[None, :, 1])
        d[np.diag_indices(w.n)] = np.inf
        assert d.min() >= 2 * w.scenario.radius - 1e-12
        assert np.all((w.pos >= w.scenario.radius) & (w.pos[:, :1] <= w.width) & (w.pos[:, 1:] <= w.height))


def test_turn_rate_is_clipped_to_omega_max_and_nan_means_no_turn() -> None:
    w = world_with([(20.5, 10.5, 0.0), (5.5, 30.5, 0.0)])
    w.step(np.array([10.0, np.nan]), np.ones(2, dtype=int))
    assert w.heading[0] == pytest.approx(w.scenario.omega_max)
    assert w.heading[1] == 0.0


def test_quadrants_count_robots_relative_to_heading() -> None:
    me = (20.5, 20.5, 0.0)
    others = [(22.5, 21.5, 0), (18.5, 21.5, 0), (18.5, 19.5, 0), (22.5, 19.5, 0), (23.5, 20.0, 0),
              (20.5, 35.0, 0)]  # the last is beyond the 8-cell sense range
    w = world_with([me, *others])
    assert w.quadrants[0].tolist() == [1, 1, 1, 2]  # front-left, back-left, back-right, front-right
    # facing +y, "ahead" is +y and "left" is -x
    w2 = world_with([(20.5, 20.5, math.pi / 2), *others])
    assert w2.quadrants[0].tolist() == [1, 1, 2, 1]


def test_entering_a_cell_cleans_it_and_rewards_its_dirt() -> None:
    w = world_with([(10.5, 10.5, 0.0)])
    target = w.free_index[10 * w.width + 11]
    expected = w.dirt.at(np.array([target]), 1)[0]
    w.step(np.zeros(1), np.ones(1, dtype=int))
    assert w.cell[0] == target
    assert w.reward[0] == expected > 0
    assert w.dirt_here[0] == expected
    assert w.dirt.levels(w.tick)[target] == 0.0


def test_a_robot_whose_tool_does_not_match_the_zone_cleans_nothing() -> None:
    s = load_scenario("clean").with_overrides(zones=(Rect(0, 0, 44, 36, "vacuum"),))
    w = world_with([(10.5, 10.5, 0.0), (10.5, 20.5, 0.0)], scenario=s)
    w.step(np.zeros(2), np.array([1, 2]))  # sweep tool, vacuum tool
    assert w.reward[0] == 0.0 and w.reward[1] > 0
    assert w.zone_here.tolist() == [2, 2]


def test_meetings_are_reported_once_when_robots_come_within_range() -> None:
    w = world_with([(10.5, 10.5, 0.0), (14.0, 10.5, math.pi)])
    assert w.met == [[], []]
    w.step(np.zeros(2), np.ones(2, dtype=int))  # now 1.5 apart: within the 2-cell meeting range
    assert w.met == [[1], [0]]
    w.step(np.array([math.pi / 4, math.pi / 4]), np.ones(2, dtype=int))
    assert w.met == [[], []]


def test_position_and_collision_sensors_in_the_frame() -> None:
    w = world_with([(0.6, 10.5, math.pi)])
    w.step(np.zeros(1), np.ones(1, dtype=int))
    assert (w.pos[0, 0], w.pos[0, 1], bool(w.collision[0]), w.tick) == (0.6, 10.5, True, 1)
    assert w.zone_here[0] == 0 and w.quadrants[0].tolist() == [0, 0, 0, 0]


def test_a_world_rebuilt_from_a_checkpoint_continues_bit_for_bit() -> None:
    """World checkpoints (a killed world restarts): save across a zone switch, load into a fresh world
    built from another seed, and both give the same dirt, poses and meetings from then on."""
    sc = load_scenario("zone-switch").with_overrides(zone_switch_at=150)
    rng = np.random.default_rng(2)
    a = World(sc, seed=4)
    for _ in range(200):
        a.step(rng.uniform(-0.5, 0.5, a.n), rng.integers(1, 3, a.n))
    a.set_active(3, False)
    state = {k: v.copy() for k, v in a.state().items()}
    b = World(sc, seed=77)
    b.load_state(state)
    for _ in range(300):
        turn, tool = rng.uniform(-0.5, 0.5, a.n), rng.integers(1, 3, a.n)
        a.step(turn, tool)
        b.step(turn, tool)
        assert a.total_dirt() == b.total_dirt()
        assert np.array_equal(a.pos, b.pos) and a.met_count == b.met_count
    assert a.tick == b.tick == 500 and not b.active[3]


def test_zone_dirt_sums_the_levels_of_each_zones_own_cells() -> None:
    w = World(load_scenario("two-zones-separate"), seed=2)
    for _ in range(20):
        w.step(np.zeros(w.n), np.ones(w.n, dtype=int))  # sweep tools: the vacuum zone is left to grow
    levels, zones = w.dirt.levels(w.tick), w.zone_of_free
    got = w.zone_dirt()
    want = {name: float(levels[zones == code].sum())
            for name, code in (("any", ZONE_ANY), ("sweep", ZONE_SWEEP), ("vacuum", ZONE_VACUUM))}
    assert got == pytest.approx(want, rel=1e-12) and got["sweep"] != pytest.approx(got["vacuum"], rel=1e-3)


def test_a_world_restored_from_a_checkpoint_keeps_which_cells_were_ever_cleaned_and_its_revisit_figures() -> None:
    """A cell first cleaned before the checkpoint and again after it has an interval: the restored world must
    count it as the uninterrupted one does."""
    sc = load_scenario("clean")
    rng = np.random.default_rng(5)
    a = World(sc, seed=4)
    a.start_revisit_window()
    for _ in range(150):
        a.step(rng.uniform(-0.5, 0.5, a.n), np.ones(a.n, dtype=int))
    b = World(sc, seed=78)
    b.load_state({k: v.copy() for k, v in a.state().items()})
    assert np.array_equal(b.dirt.cleaned_ever, a.dirt.cleaned_ever) and a.dirt.cleaned_ever.any()
    for _ in range(250):
        turn = rng.uniform(-0.5, 0.5, a.n)
        a.step(turn, np.ones(a.n, dtype=int))
        b.step(turn, np.ones(b.n, dtype=int))
    assert b.revisit_stats() == a.revisit_stats() and math.isfinite(a.revisit_stats()["revisit_interval"])
    assert np.array_equal(b.window_interval_n, a.window_interval_n)


def test_the_revisit_window_counts_from_the_very_next_tick_and_not_before() -> None:
    w = world_with([(10.5, 10.5, 0.0)])
    w.step(np.zeros(1), np.ones(1, dtype=int))  # cleans a cell before the window: not counted
    assert w.window_cleanings.sum() == 0
    w.start_revisit_window()
    w.step(np.zeros(1), np.ones(1, dtype=int))  # the next tick's cleaning is the window's first
    assert w.window_cleanings.sum() == 1 and w.window_cleanings[w.cell[0]] == 1
    fresh = world_with([(10.5, 10.5, 0.0)])
    fresh.start_revisit_window()  # at tick 0: the run's first tick is the window's first
    fresh.step(np.zeros(1), np.ones(1, dtype=int))
    assert fresh.window_cleanings.sum() == 1
