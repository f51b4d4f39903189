"""A world restarted from its checkpoint replays the ticks after it; its robots return to the states
they kept at that checkpoint (Sense.checkpoint), so the run goes on as if nothing had stopped. Over
the in-memory transport: a world that crashes alone, and a whole swarm that loses its power."""

import asyncio
import json
import shutil

import pytest
from memnodes import START

from swarm import wire
from swarm.brain import Body, Brains
from swarm.engine import simulate
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_files import checkpoint_slots
from swarm.robot_service import RobotConfig, RobotNode
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.world import World

ROBOTS, SEED, STEPS = 4, 3, 400
CRASH_AT = 230  # ticks: past the checkpoint of tick 200 and most robots' next save, before the next checkpoint
EVERY = 50  # ticks between world checkpoints; the robots save every 50 too, each on its own tick


@pytest.fixture
def run(clean):
    scenario = clean.with_overrides(robots=ROBOTS)
    spec = RunSpec(scenario, BrainParams(), SEED, STEPS)
    return scenario, spec, simulate(scenario, spec.params, SEED, STEPS)["trace_sha256"]


def world_node(bus: MemoryBus, scenario, spec: RunSpec, out, resume: bool) -> WorldNode:
    # checkpoint_min_seconds 0: a fast in-memory run would otherwise write one a second, maybe none
    cfg = WorldConfig(steps=STEPS, deadline=1.0, start_timeout=START, out=out, config=spec.to_config("memory"),
                      resume=resume, run_id=spec.run_id, checkpoint_every=EVERY, checkpoint_min_seconds=0)
    return WorldNode(MemoryTransport(bus), World(scenario, SEED), cfg, Genomes(GenomeLayout()))


def robot_nodes(bus: MemoryBus, scenario, spec: RunSpec, folder, resume: bool) -> list[RobotNode]:
    # world_timeout 5 s: the robots outlast the world's restart and leave soon after the run's end
    return [RobotNode(MemoryTransport(bus), Brains([i], spec.params, Body.of(scenario), SEED),
                      RobotConfig(rid=wire.robot_id(i, ROBOTS), state_dir=folder / wire.robot_id(i, ROBOTS),
                                  resume=resume, run_id=spec.run_id, world_timeout=5, steps=STEPS))
            for i in range(ROBOTS)]


def at_tick(world: WorldNode, tick: int, then) -> None:
    """Call `then()` once the world has advanced to `tick`: the in-memory swarm runs hundreds of ticks
    between two looks of a polling test, so the moment is taken from inside."""
    advance = world._advance

    def advance_then(index: int, checkpoint: bool) -> None:
        advance(index, checkpoint)
        if world.world.tick == tick:
            then()

    world._advance = advance_then


class Crash(Exception):
    """The world's process dies here: it writes nothing more, and its token vanishes (its handles close)."""


def crash() -> None:
    raise Crash  # not a task's cancel: Python 3.11's wait_for may swallow one whose wait just ended


async def crash_at(world: WorldNode, tick: int) -> None:
    at_tick(world, tick, crash)
    with pytest.raises(Crash):
        await world.run()


def test_a_world_that_crashed_alone_and_replays_from_its_checkpoint_gives_the_uninterrupted_trace(run, tmp_path):
    scenario, spec, uninterrupted = run
    bus = MemoryBus()
    robots = robot_nodes(bus, scenario, spec, tmp_path, resume=False)

    async def go():
        robot_tasks = [asyncio.create_task(r.run()) for r in robots]
        first = world_node(bus, scenario, spec, tmp_path / "world", resume=False)
        await crash_at(first, CRASH_AT)
        again = world_node(bus, scenario, spec, tmp_path / "world", resume=True)
        summary = await asyncio.wait_for(again.run(), 60)
        await asyncio.gather(*robot_tasks, return_exceptions=True)
        return summary, again

    summary, world = asyncio.run(go())
    assert world.resumes == 1 and summary["final_tick"] == STEPS
    assert all(r.rollbacks == 1 for r in robots)  # every robot had run past tick 200, and went back to it
    assert world.counters["acts_missing"] == 0
    assert summary["trace_sha256"] == uninterrupted


def test_a_swarm_that_lost_its_power_resumes_to_the_uninterrupted_trace(run, tmp_path):
    """The disk as it was at one instant mid-run (a power loss: nobody saved on the way out), then every
    part with --resume: the world goes back to its checkpoint, each robot from its own last save (most
    of them past it, some behind) to its state at that checkpoint."""
    scenario, spec, uninterrupted = run
    live, frozen = tmp_path / "live", tmp_path / "frozen"

    async def first_life():
        bus = MemoryBus()
        world, robots = world_node(bus, scenario, spec, live / "world", False), robot_nodes(bus, scenario, spec,
                                                                                          live, False)
        tasks = [asyncio.create_task(r.run()) for r in robots]

        def power_loss():
            shutil.copytree(live, frozen)  # the in-memory bus runs every node on this thread: nothing writes meanwhile
            for task in tasks:
                task.cancel()
            crash()

        at_tick(world, CRASH_AT, power_loss)
        with pytest.raises(Crash):
            await world.run()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def second_life():
        bus = MemoryBus()
        world, robots = world_node(bus, scenario, spec, frozen / "world", True), robot_nodes(bus, scenario, spec,
                                                                                           frozen, True)
        tasks = [asyncio.create_task(r.run()) for r in robots]
        summary = await asyncio.wait_for(world.run(), 60)
        await asyncio.gather(*tasks, return_exceptions=True)
        return summary, world, robots

    asyncio.run(first_life())
    summary, world, robots = asyncio.run(second_life())
    assert world.resumes == 1 and summary["final_tick"] == STEPS
    assert all(r.resumes == 1 for r in robots) and sum(r.rollbacks for r in robots) >= ROBOTS - 1
    assert summary["trace_sha256"] == uninterrupted


def test_a_robot_keeps_its_states_at_the_last_two_checkpoints_and_no_others(clean, tmp_path):
    """The world's newest checkpoint on disk is one of the last two it announced (it may die writing
    the last): a robot keeps both, and a frame without the mark saves nothing."""
    node = RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), Body.of(clean), 1),
                     RobotConfig(rid="r00", state_dir=tmp_path, run_id="run-a"))
    for tick in (99, 199, 299):
        node.brains.advance_one(tick, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0)
        node.last_tick = tick
        node.save_checkpoint(tick)
    kept = [json.loads(str(s["node"]))["last_tick"] for s in checkpoint_slots(tmp_path).records()]
    assert kept == [299, 199] and sorted(node.at_checkpoints) == [199, 299]
    assert not node.return_to_checkpoint(99) and node.return_to_checkpoint(199) and node.last_tick == 199
