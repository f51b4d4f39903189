"""Embedded-engine speed: steps per second for swarms of several sizes. For more robots than the
scenario's, the arena grows to keep the scenario's cells per robot (the paper's density)."""

from __future__ import annotations

import math
import time

from swarm.engine import Embedded
from swarm.params import BrainParams
from worldsim.scenario import Scenario


def scaled(scenario: Scenario, robots: int) -> Scenario:
    if robots <= scenario.robots:
        return scenario.with_overrides(robots=robots)
    f = math.sqrt(robots / scenario.robots)
    return scenario.with_overrides(robots=robots, width=round(scenario.width * f),
                                   height=round(scenario.height * f), zones=(), walls=())


def measure(scenario: Scenario, robots: int, steps: int, seed: int = 1, policy: str = "evolve") -> dict:
    """The scenario's own brain defaults (as `swarm sim`), with `policy`."""
    s = scaled(scenario, robots)
    sim = Embedded(s, BrainParams.from_dict(scenario.brain).with_overrides(policy=policy), seed)
    for _ in range(min(50, steps)):  # warm up: compile the world's kernels, fill caches
        sim.step()
    start = time.perf_counter()
    for _ in range(steps):
        sim.step()
        sim.world.total_dirt()
    elapsed = time.perf_counter() - start
    return {"robots": robots, "arena": f"{s.width}x{s.height}", "steps": steps,
            "seconds": elapsed, "steps_per_second": steps / elapsed}
