"""A second process started as a robot the world already has (`swarm robot --id r00` on a second host, say): it
asks the world, before it declares itself, and refuses once the other has outlasted a lease, instead of acting
for r00 beside it (docs/protocol.md, the `run` reply's `present`)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from memnodes import DEADLINE, SETTLE, START

from swarm import wire
from swarm.brain import Body, Brains
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_service import IdTaken, RobotConfig, RobotNode
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World

KEYS = wire.Keys("default")
STEPS = 100_000  # ticks: more than a test lets run (it stops the world), so the world steps r00 all along
WAIT = 0.3  # s the newcomer waits for the other r00 to go: stands for the lease, which the in-memory bus has none of
LIMIT = 20.0  # s for a whole test: the run, or the wait and the refusal; only a hang hits it


def spec(clean: Scenario) -> RunSpec:
    return RunSpec(clean.with_overrides(robots=1), BrainParams(), 1, STEPS)


def world(clean: Scenario, bus: MemoryBus) -> WorldNode:
    s = spec(clean)
    return WorldNode(MemoryTransport(bus), World(s.scenario, 1),
                     WorldConfig(steps=STEPS, deadline=DEADLINE, start_timeout=START, config=s.to_config("memory"),
                                 run_id=s.run_id), Genomes(GenomeLayout()))


def r00(clean: Scenario, bus: MemoryBus, state_dir: Path | None = None) -> RobotNode:
    s = spec(clean)
    return RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(s.scenario), 1),
                     RobotConfig(rid="r00", run_id=s.run_id, steps=STEPS, id_wait=WAIT, world_timeout=2,
                                 state_dir=state_dir))


def test_a_second_process_as_a_robot_the_world_has_refuses_and_never_acts(clean: Scenario, tmp_path: Path) -> None:
    """A user's audit: a second `swarm robot --id r00` started mid-run (4 robots, seed 1) acted beside the first,
    the world took whichever act came first (17,337 ticks of 20,000 twice), and the trace was not the seed's.
    Its state folder stays as it found it: it had held a checkpoint state and an empty births.log, which a
    `--resume` of that folder would have taken up."""
    bus = MemoryBus()
    second_folder = tmp_path / "second"
    second_folder.mkdir()
    w, first, second = world(clean, bus), r00(clean, bus), r00(clean, bus, second_folder)
    acts: list[bytes] = []

    async def go() -> None:
        tasks = [asyncio.create_task(w.run()), asyncio.create_task(first.run())]
        while w.world.tick < 5:
            await asyncio.sleep(SETTLE)
        second_put = second.t.put
        second.t.put = lambda key, payload: (acts.append(payload) if key.endswith("/act") else None,  # type: ignore
                                             second_put(key, payload))
        with pytest.raises(IdTaken, match="robot r00 is in swarm 'default' already"):
            await asyncio.wait_for(second.run(), LIMIT)
        w.stop()  # and r00 with the world's end
        await asyncio.wait_for(asyncio.gather(*tasks), LIMIT)

    asyncio.run(asyncio.wait_for(go(), LIMIT))
    assert acts == [] and second.counters["frames"] == 0
    assert sorted(p.name for p in second_folder.iterdir()) == []
    assert w.counters["acts_duplicate"] == 0 and w.world.tick > 5


def test_a_robot_whose_other_self_goes_within_the_wait_joins(clean: Scenario) -> None:
    """One that died without closing its links (a power loss) keeps its token until its lease runs out: a robot
    started in its place waits that long, then joins."""
    bus = MemoryBus()
    w, second = world(clean, bus), r00(clean, bus)
    gone = MemoryTransport(bus)
    gone.token(KEYS.alive_robot("r00"))
    second.cfg.id_wait = LIMIT

    async def go() -> None:
        task = asyncio.create_task(w.run())
        while not w.present:
            await asyncio.sleep(SETTLE)
        joined = asyncio.create_task(second.run())
        await asyncio.sleep(WAIT)
        gone.close()  # its lease ran out: the world parks it, and the second one declares itself
        while second.counters["frames"] < 10:
            await asyncio.sleep(SETTLE)
        w.stop()
        await asyncio.wait_for(asyncio.gather(task, joined), LIMIT)

    asyncio.run(asyncio.wait_for(go(), LIMIT))
    assert second.counters["frames"] >= 10


def test_a_robot_that_finds_no_world_of_its_swarm_names_the_worlds_of_others(
        clean: Scenario, capsys: pytest.CaptureFixture[str]) -> None:
    """A robot given another --swarm than its world's (a user's audit: --swarm wrong beside a world of --swarm
    right, the robot dialling it) said only `no world for 8 s`, and its robots part asked whether the world was
    up and -e reached it: both were."""
    bus = MemoryBus()
    MemoryTransport(bus).token(wire.Keys("right").alive_world)
    node = RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1),
                     RobotConfig(rid="r00", swarm="wrong", world_timeout=0.4))  # s: soon given up, in memory
    asyncio.run(asyncio.wait_for(node.run(), LIMIT))
    assert node.gave_up and node.worlds_of_other_swarms == ["right"]
    assert "a world of swarm 'right' is on the network, none of swarm 'wrong'" in capsys.readouterr().err


def test_a_robot_the_liveliness_query_no_longer_sees_is_not_taken(clean: Scenario) -> None:
    """The membership's take-back only adds robots: a leave the liveliness stream ever lost left the robot in
    `present`, and every restart of it waited a lease and refused, for good. The last liveliness query has the
    say too, once one has answered."""
    w = world(clean, MemoryBus())
    w.present.add(0)
    assert w._has_robot(0)  # no query answered yet: present alone
    w.alive_by_query = set()  # the last query saw no token of r00: its leave was lost
    assert not w._has_robot(0)
    w.alive_by_query = {0}
    assert w._has_robot(0)
    w.present.discard(0)
    assert not w._has_robot(0)  # gone by the stream: gone
