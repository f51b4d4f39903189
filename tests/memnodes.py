"""What the in-memory node tests share: timing constants, a whole swarm on one bus, a lone robot."""

from __future__ import annotations

import asyncio
import threading
import time
from pathlib import Path
from typing import Any

from swarm import wire
from swarm.brain import Body, Brains
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World

# The in-memory bus delivers synchronously, so these only have to outlast the scheduling of a loaded
# 2-core machine; none of them is a speed expectation.
SETTLE = 0.05  # s for a node's subscriptions and tokens to be in place before a test feeds it
POLL = 0.005  # s between looks at the world's tick while a test waits for its moment
DEADLINE = 0.5  # s a lockstep tick waits for its acts: in-memory robots answer in well under 1 ms
START = 5  # s the world waits for its robots at start: they are there at once


async def run_on_bus(scenario: Scenario, params: BrainParams, seed: int, steps: int, tmp_path: Path,
                     kill: tuple[int, int] | None = None) -> tuple[dict[str, Any], WorldNode, list[RobotNode]]:
    bus = MemoryBus()
    spec = RunSpec(scenario, params, seed, steps)
    genomes = Genomes(GenomeLayout())
    world_cfg = WorldConfig(steps=steps, deadline=DEADLINE, start_timeout=START, out=tmp_path / "world",
                            config=spec.to_config("memory"))
    world = WorldNode(MemoryTransport(bus), World(scenario, seed), world_cfg, genomes)
    robots = []
    for i in range(scenario.robots):
        rid = wire.robot_id(i, scenario.robots)
        # world_timeout 2 s: a robot whose world is gone gives up soon after the run's end
        robots.append(RobotNode(MemoryTransport(bus), Brains([i], params, Body.of(scenario), seed),
                                RobotConfig(rid=rid, state_dir=tmp_path / rid, world_timeout=2)))
    robot_tasks = [asyncio.create_task(r.run()) for r in robots]
    world_task = asyncio.create_task(world.run())
    if kill is not None:
        tick, index = kill
        while world.world.tick < tick:
            await asyncio.sleep(POLL)
        robot_tasks[index].cancel()
        robots[index].t.close()  # its token vanishes, as when a process dies
    summary = await world_task
    await asyncio.gather(*robot_tasks, return_exceptions=True)
    return summary, world, robots


def lone_robot(clean: Scenario, world_timeout: float) -> tuple[RobotNode, MemoryTransport]:
    """Robot r00 on a bus of its own, and another transport on that bus to feed it."""
    bus = MemoryBus()
    node = RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1),
                     RobotConfig(rid="r00", world_timeout=world_timeout))
    return node, MemoryTransport(bus)


def sense_frame(t: int, rid: str = "r00") -> bytes:
    return wire.encode_sense(wire.Sense(rid, t, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, []))


def slow_lone_robot(clean: Scenario, seconds: float) -> tuple[RobotNode, WorldNode, threading.Event]:
    """A lone robot whose every frame stays in hand for `seconds`, and an event set when one is."""
    node, world = lone_robot(clean, world_timeout=60)
    real_step, in_hand = node.step, threading.Event()

    def slow_step(f: wire.Sense) -> tuple[float, int]:
        in_hand.set()
        time.sleep(seconds)
        return real_step(f)

    node.step = slow_step
    return node, world, in_hand
