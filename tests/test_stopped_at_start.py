"""A world stopped while it waits for its robots at its start (Ctrl-C or SIGTERM a second into `swarm run`,
with some robots not there yet) has run no tick: its checkpoint must not record the few robots there at that
moment as the run's, or the resume waits for those alone, starts without the others and forks the run (seen:
a `swarm run --robots 3` stopped at tick 0 with r00 alone joined resumed to another trace, with one robot)."""

import asyncio
from pathlib import Path
from typing import Any

from memnodes import POLL
from test_checkpoint_returns import robot_nodes, run, world_node  # noqa: F401 (run: a fixture)

from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus
from swarm.world_service import WorldNode
from worldsim.scenario import Scenario

LATE = 0.5  # s between the first robot of a resume and the others: well inside the world's START wait for them


async def stopped_waiting(world: WorldNode, robots: list, present: int) -> dict[str, Any] | None:
    """Run the world and the first `present` robots until those are there, then stop the world (its run ends
    while it still waits for the others), and the robots on its end."""
    tasks = [asyncio.create_task(r.run()) for r in robots[:present]]
    world_task = asyncio.create_task(world.run())
    while len(world.present) < present:
        await asyncio.sleep(POLL)
    world.stop()
    summary = await asyncio.wait_for(world_task, 30)
    for r in robots[:present]:
        r.stop()
    await asyncio.gather(*tasks, return_exceptions=True)
    return summary


def resumed_to_the_end(scenario: Scenario, spec: RunSpec, folder: Path) -> tuple[dict[str, Any], WorldNode]:
    """The whole run resumed, r00 first and the others LATE later, as a launcher's robots come one by one: a
    world that waits for r00 alone has ticked without them by then."""
    async def go() -> tuple[dict[str, Any], WorldNode]:
        bus = MemoryBus()
        world = world_node(bus, scenario, spec, folder / "world", resume=True)
        robots = robot_nodes(bus, scenario, spec, folder, resume=True)
        world_task = asyncio.create_task(world.run())
        tasks = [asyncio.create_task(robots[0].run())]
        await asyncio.sleep(LATE)
        tasks += [asyncio.create_task(r.run()) for r in robots[1:]]
        summary = await asyncio.wait_for(world_task, 60)
        await asyncio.gather(*tasks, return_exceptions=True)
        return summary, world

    return asyncio.run(go())


def test_a_world_stopped_while_it_waits_for_its_robots_resumes_with_all_of_them(
        run: tuple[Scenario, RunSpec, str], tmp_path: Path) -> None:  # noqa: F811
    scenario, spec, uninterrupted = run

    async def first_life() -> dict[str, Any] | None:
        bus = MemoryBus()
        world = world_node(bus, scenario, spec, tmp_path / "world", resume=False)
        return await stopped_waiting(world, robot_nodes(bus, scenario, spec, tmp_path, resume=False), 1)

    stopped = asyncio.run(first_life())
    assert stopped is not None and stopped["final_tick"] == 0  # stopped before its first tick
    summary, world = resumed_to_the_end(scenario, spec, tmp_path)
    assert summary["final_tick"] == spec.steps and world.counters["acts_missing"] == 0
    assert summary["trace_sha256"] == uninterrupted


def test_a_resumed_world_stopped_while_it_waits_keeps_the_robots_of_its_checkpoint(
        run: tuple[Scenario, RunSpec, str], tmp_path: Path) -> None:  # noqa: F811
    """A run stopped mid-run, then its --resume stopped while it waits for the robots of its checkpoint,
    with one of them back: the next --resume waits for all of them again, and ends with the run's trace."""
    scenario, spec, uninterrupted = run

    async def first_life() -> None:
        bus = MemoryBus()
        world = world_node(bus, scenario, spec, tmp_path / "world", resume=False)
        robots = robot_nodes(bus, scenario, spec, tmp_path, resume=False)
        tasks = [asyncio.create_task(r.run()) for r in robots]
        world_task = asyncio.create_task(world.run())
        while world.world.tick < 130:  # past the checkpoint of tick 100
            await asyncio.sleep(POLL)
        world.stop()
        await asyncio.wait_for(world_task, 30)
        await asyncio.gather(*tasks, return_exceptions=True)

    async def stopped_resume() -> dict[str, Any] | None:
        bus = MemoryBus()
        world = world_node(bus, scenario, spec, tmp_path / "world", resume=True)
        return await stopped_waiting(world, robot_nodes(bus, scenario, spec, tmp_path, resume=True), 1)

    asyncio.run(first_life())
    asyncio.run(stopped_resume())
    summary, world = resumed_to_the_end(scenario, spec, tmp_path)
    assert summary["final_tick"] == spec.steps
    assert summary["trace_sha256"] == uninterrupted
