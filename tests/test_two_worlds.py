"""Two worlds of one swarm on one network: the one that has not started its run yet refuses to, once the other
has outlasted a lease, instead of splitting the robots with it (docs/protocol.md, `other_worlds_seen`)."""

from __future__ import annotations

import asyncio

import pytest
from memnodes import DEADLINE, SETTLE, START

from swarm import wire
from swarm.genome import GenomeLayout, Genomes
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_membership import OtherWorld
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World

KEYS = wire.Keys("default")
OTHER = KEYS.alive_world_instance("0123456789abcdef")
WAIT = 0.3  # s the world waits for the other to go: stands for the lease, which the in-memory bus has none of
LIMIT = 10.0  # s for the whole run of a test: 2 ticks in memory, or the wait and the refusal; only a hang hits it


def world(clean: Scenario, bus: MemoryBus) -> WorldNode:
    return WorldNode(MemoryTransport(bus), World(clean.with_overrides(robots=1), 1),
                     WorldConfig(steps=2, deadline=DEADLINE, start_timeout=START, other_world_wait=WAIT),
                     Genomes(GenomeLayout()))


def robot_r00(bus: MemoryBus) -> MemoryTransport:
    """A robot that is there and acts on every frame: a world beside it starts at once."""
    t = MemoryTransport(bus)
    t.subscribe(KEYS.sense("r00"), lambda key, payload: t.put(KEYS.act("r00"), wire.encode_act(
        wire.Act("r00", wire.decode_sense(payload).tick, 0.0, 1))))
    t.token(KEYS.alive_robot("r00"))
    return t


def test_a_world_that_finds_another_world_of_its_swarm_before_its_start_refuses(clean: Scenario) -> None:
    """A user's audit: a second `swarm world` of the swarm beside a running one. Both said so in their logs, both
    ran, the robots acted for both, and one finished while the other held its clock for good (no robot left)."""
    bus = MemoryBus()
    running = MemoryTransport(bus)
    running.token(KEYS.alive_world)
    running.token(OTHER)
    robot_r00(bus)
    second = world(clean, bus)
    with pytest.raises(OtherWorld, match="another world of swarm 'default' is on the network") as refused:
        asyncio.run(asyncio.wait_for(second.run(), LIMIT))
    assert OTHER in str(refused.value) and "--swarm" in str(refused.value)
    assert second.counters["frames_sent"] == 0 and second.world.tick == 0


def test_a_world_whose_other_world_goes_within_the_wait_runs(clean: Scenario) -> None:
    """A world that died without closing its links (a power loss) keeps its token until its lease runs out: a
    world started in its place waits that long before it refuses."""
    bus = MemoryBus()
    dead = MemoryTransport(bus)
    dead.token(OTHER)
    robot_r00(bus)
    second = world(clean, bus)

    async def go() -> None:
        task = asyncio.create_task(second.run())
        await asyncio.sleep(SETTLE)
        dead.close()  # its lease ran out
        await asyncio.wait_for(task, LIMIT)

    asyncio.run(go())
    assert second.world.tick == 2 and second.counters["other_worlds_seen"] == 1


def test_a_world_stopped_while_it_waits_does_not_refuse(clean: Scenario) -> None:
    bus = MemoryBus()
    MemoryTransport(bus).token(OTHER)
    robot_r00(bus)
    second = world(clean, bus)
    second.cfg.other_world_wait = LIMIT

    async def go() -> None:
        task = asyncio.create_task(second.run())
        await asyncio.sleep(SETTLE)
        second.stop()
        await asyncio.wait_for(task, LIMIT)

    asyncio.run(go())
    assert second.counters["frames_sent"] == 0
