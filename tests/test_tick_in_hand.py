"""A launcher killed alone, and robots that leave in the tick in hand: the world must end that tick with
its robots still there, or count the acts it went on without (a resumed run is then another run)."""

import asyncio

import pytest
from memnodes import DEADLINE, SETTLE, START, lone_robot, sense_frame

from swarm import wire
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World


@pytest.mark.parametrize("world_ends_by", ["token", "end", "grace"])
def test_a_robot_whose_launcher_died_acts_until_its_world_has_stopped(clean: Scenario, world_ends_by: str) -> None:
    """PARENT_GONE (its launcher was killed): the world, stopped in the same instant, still waits for the acts
    of the tick in hand. The robot acts on that frame, and stops once the world has (its token gone, or its
    end), or after its grace; a robot stopped at once left the tick without its act, and forked the run."""
    node, world = lone_robot(clean, world_timeout=60)
    keys, acts = wire.Keys("default"), []
    grace = 0.3 if world_ends_by == "grace" else 30.0  # s: 30, longer than the test waits for the robot's end

    async def go() -> None:
        world.subscribe(keys.act("r00"), lambda key, payload: acts.append(wire.decode_act(payload).tick))
        token = world.token(keys.alive_world)
        task = asyncio.create_task(node.run())
        await asyncio.sleep(2 * SETTLE)
        node.stop_with_world(grace)
        world.put(keys.sense("r00"), sense_frame(0))  # the tick in hand
        await asyncio.sleep(SETTLE)
        assert not task.done()
        if world_ends_by == "token":
            token.close()
        elif world_ends_by == "end":
            world.put(keys.control, wire.encode_control(wire.Control("end", 1)))
        await asyncio.wait_for(task, 5)

    asyncio.run(go())
    assert acts == [0]


def test_a_robot_whose_launcher_died_with_no_world_there_stops_at_once(clean: Scenario) -> None:
    node, _ = lone_robot(clean, world_timeout=60)

    async def go() -> None:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(2 * SETTLE)
        node.stop_with_world(30.0)  # s: far longer than the wait below
        await asyncio.wait_for(task, 5)

    asyncio.run(go())
    assert node.stopping.is_set()


def test_a_robot_that_leaves_while_the_world_waits_for_its_act_is_counted(clean: Scenario) -> None:
    """A robot whose token vanished in the tick in hand (a world frozen past its lease, a robot killed) is
    parked and the tick goes on without its act; that was counted nowhere, so a run that had forked this way
    said nothing of it. A robot that leaves between ticks, or after the deadline gave up on it, is not."""
    scenario = clean.with_overrides(robots=3)
    spec = RunSpec(scenario, BrainParams(), 1, 100)
    world = WorldNode(MemoryTransport(MemoryBus()), World(scenario, 1),
                      WorldConfig(steps=100, deadline=DEADLINE, start_timeout=START, config=spec.to_config("memory")),
                      Genomes(GenomeLayout()))
    world._loop, world._all_in = asyncio.new_event_loop(), asyncio.Event()  # as run() sets them
    keys, (r0, r1, r2) = wire.Keys("default"), (wire.robot_id(i, 3) for i in range(3))
    try:
        for rid in (r0, r1, r2):
            world._on_alive(keys.alive_robot(rid), True)
        world._await_acts(0, [0, 1, 2])
        world._on_alive(keys.alive_robot(r0), False)  # in the tick in hand
        assert world.counters["acts_lost_robot_left"] == 1
        assert world.pending == {1, 2}  # the tick waits no longer for the one that left: not its deadline
        world._waiting_tick = -1  # the deadline gave up on r1 and r2 (counted in acts_missing there)
        world._on_alive(keys.alive_robot(r1), False)
        world._await_acts(1, [])
        world._on_alive(keys.alive_robot(r2), False)  # between ticks: nothing of it was awaited
        assert world.counters["acts_lost_robot_left"] == 1 and world.counters["robots_left"] == 3
    finally:
        world._loop.close()
