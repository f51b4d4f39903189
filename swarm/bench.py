"""Embedded-engine speed: steps per second for swarms of several sizes. For more robots than the
scenario's, the arena grows to keep the scenario's cells per robot (the paper's density), its zones and
walls with it."""

from __future__ import annotations

import math
import time
from dataclasses import replace

from swarm.engine import Embedded
from swarm.params import BrainParams
from worldsim.scenario import Rect, Scenario


def _scaled_edge(v: int, old: int, new: int) -> int:
    """A rectangle's edge at `v` of a side `old` cells long, on that side grown to `new`."""
    return min(new, round(v * new / old))


def scaled(scenario: Scenario, robots: int) -> Scenario:
    """The scenario with `robots`, in an arena grown to its density: every zone's and wall's edges scale with
    the arena's (a two-task scenario scaled up had lost its zones, and so its two tasks, with no word)."""
    if robots <= scenario.robots:
        return scenario.with_overrides(robots=robots)
    f = math.sqrt(robots / scenario.robots)
    width, height = round(scenario.width * f), round(scenario.height * f)

    def grown(r: Rect) -> Rect:
        x0, x1 = (_scaled_edge(v, scenario.width, width) for v in (r.x0, r.x1))
        y0, y1 = (_scaled_edge(v, scenario.height, height) for v in (r.y0, r.y1))
        return replace(r, x0=x0, x1=x1, y0=y0, y1=y1)

    return scenario.with_overrides(robots=robots, width=width, height=height,
                                   zones=tuple(map(grown, scenario.zones)), walls=tuple(map(grown, scenario.walls)))


def measure(scenario: Scenario, robots: int, steps: int, seed: int = 1, policy: str = "evolve") -> dict:
    """The scenario's own brain defaults (as `swarm sim`), with `policy`."""
    s = scaled(scenario, robots)
    sim = Embedded(s, BrainParams.from_dict(scenario.brain).with_overrides(policy=policy), seed)
    def tick() -> None:  # what a recorded run does a tick
        sim.step()
        sim.world.total_dirt()

    for _ in range(min(50, steps)):  # warm up: the very ticks timed, so every kernel is compiled or loaded first
        tick()  # (total_dirt's kernel was loaded inside the timing: at --steps 100, half the first size's time)
    start = time.perf_counter()
    for _ in range(steps):
        tick()
    elapsed = time.perf_counter() - start
    return {"robots": robots, "arena": f"{s.width}x{s.height}", "steps": steps,
            "seconds": elapsed, "steps_per_second": steps / elapsed}
