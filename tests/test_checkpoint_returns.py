"""A world restarted from its checkpoint replays the ticks after it; its robots return to the states
they kept at that checkpoint (Sense.checkpoint), so the run goes on as if nothing had stopped. Over
the in-memory transport: a world that crashes alone, and a whole swarm that loses its power."""

import asyncio
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from memnodes import START, sense_frame

from swarm import wire
from swarm.brain import Body, Brains
from swarm.engine import simulate
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_files import brain_slots, checkpoint_slots
from swarm.robot_service import RobotConfig, RobotNode
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario, load_scenario
from worldsim.world import World

ROBOTS, SEED, STEPS = 4, 3, 400
CRASH_AT = 230  # ticks: past the checkpoint of tick 200 and most robots' next save, before the next checkpoint
# before the world's first checkpoint (tick 49), past the first saves of r03, r02 and r01 (ticks 28, 35, 42):
# a stress test's crash there forked the run, robots resuming at those ticks beside a world that started over
EARLY = 45
EVERY = 50  # ticks between world checkpoints; the robots save every 50 too, each on its own tick


@pytest.fixture
def run(clean: Scenario) -> tuple[Scenario, RunSpec, str]:
    scenario = clean.with_overrides(robots=ROBOTS)
    spec = RunSpec(scenario, BrainParams(), SEED, STEPS)
    return scenario, spec, simulate(scenario, spec.params, SEED, STEPS)["trace_sha256"]


def world_node(bus: MemoryBus, scenario: Scenario, spec: RunSpec, out: Path, resume: bool) -> WorldNode:
    # checkpoint_min_seconds 0: a fast in-memory run would otherwise write one a second, maybe none
    cfg = WorldConfig(steps=STEPS, deadline=1.0, start_timeout=START, out=out, config=spec.to_config("memory"),
                      resume=resume, run_id=spec.run_id, checkpoint_every=EVERY, checkpoint_min_seconds=0)
    return WorldNode(MemoryTransport(bus), World(scenario, SEED), cfg, Genomes(GenomeLayout()))


def robot_nodes(bus: MemoryBus, scenario: Scenario, spec: RunSpec, folder: Path, resume: bool) -> list[RobotNode]:
    # world_timeout 5 s: the robots outlast the world's restart and leave soon after the run's end
    return [RobotNode(MemoryTransport(bus), Brains([i], spec.params, Body.of(scenario), SEED),
                      RobotConfig(rid=wire.robot_id(i, ROBOTS), state_dir=folder / wire.robot_id(i, ROBOTS),
                                  resume=resume, run_id=spec.run_id, world_timeout=5, steps=STEPS))
            for i in range(ROBOTS)]


def at_tick(world: WorldNode, tick: int, then: Callable[[], None]) -> None:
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


@pytest.mark.parametrize("crash_tick", [CRASH_AT, EARLY])
def test_a_world_that_crashed_alone_and_replays_from_its_checkpoint_gives_the_uninterrupted_trace(
        run: tuple[Scenario, RunSpec, str], tmp_path: Path, crash_tick: int) -> None:
    """Before its first checkpoint the world starts over, and its robots go back to their start with it."""
    scenario, spec, uninterrupted = run
    bus = MemoryBus()
    robots = robot_nodes(bus, scenario, spec, tmp_path, resume=False)

    async def go() -> tuple[dict[str, Any], WorldNode]:
        robot_tasks = [asyncio.create_task(r.run()) for r in robots]
        first = world_node(bus, scenario, spec, tmp_path / "world", resume=False)
        await crash_at(first, crash_tick)
        again = world_node(bus, scenario, spec, tmp_path / "world", resume=True)
        summary = await asyncio.wait_for(again.run(), 60)
        await asyncio.gather(*robot_tasks, return_exceptions=True)
        return summary, again

    summary, world = asyncio.run(go())
    assert world.resumes == (crash_tick > EVERY) and summary["final_tick"] == STEPS
    assert all(r.rollbacks == 1 for r in robots)  # every robot had run past the checkpoint, and went back to it
    assert world.counters["acts_missing"] == 0
    assert summary["trace_sha256"] == uninterrupted


@pytest.mark.parametrize("crash_tick", [CRASH_AT, EARLY])
def test_a_swarm_that_lost_its_power_resumes_to_the_uninterrupted_trace(run: tuple[Scenario, RunSpec, str],
                                                                        tmp_path: Path, crash_tick: int) -> None:
    """The disk as it was at one instant mid-run (a power loss: nobody saved on the way out), then every
    part with --resume: the world goes back to its checkpoint, each robot from its own last save (most
    of them past it, some behind) to its state at that checkpoint; before the world's first checkpoint,
    the world and the robots that saved go back to the start (r00 had saved nothing)."""
    scenario, spec, uninterrupted = run
    live, frozen = tmp_path / "live", tmp_path / "frozen"

    async def first_life() -> None:
        bus = MemoryBus()
        world, robots = world_node(bus, scenario, spec, live / "world", False), robot_nodes(bus, scenario, spec,
                                                                                          live, False)
        tasks = [asyncio.create_task(r.run()) for r in robots]

        def power_loss() -> None:
            shutil.copytree(live, frozen)  # the in-memory bus runs every node on this thread: nothing writes meanwhile
            for task in tasks:
                task.cancel()
            crash()

        at_tick(world, crash_tick, power_loss)
        with pytest.raises(Crash):
            await world.run()
        await asyncio.gather(*tasks, return_exceptions=True)

    async def second_life() -> tuple[dict[str, Any], WorldNode, list[RobotNode]]:
        bus = MemoryBus()
        world, robots = world_node(bus, scenario, spec, frozen / "world", True), robot_nodes(bus, scenario, spec,
                                                                                           frozen, True)
        tasks = [asyncio.create_task(r.run()) for r in robots]
        summary = await asyncio.wait_for(world.run(), 60)
        await asyncio.gather(*tasks, return_exceptions=True)
        return summary, world, robots

    asyncio.run(first_life())
    summary, world, robots = asyncio.run(second_life())
    assert world.resumes == (crash_tick > EVERY) and summary["final_tick"] == STEPS
    assert sum(r.resumes for r in robots) >= ROBOTS - 1 and sum(r.rollbacks for r in robots) >= ROBOTS - 1
    assert summary["trace_sha256"] == uninterrupted


def lone(folder: Path, bus: MemoryBus | None = None, resume: bool = False, steps: int | None = None) -> RobotNode:
    """Robot r00 of a 4-robot swarm on its own, saving into `folder`."""
    scenario = load_scenario("clean").with_overrides(robots=ROBOTS)
    return RobotNode(MemoryTransport(bus or MemoryBus()), Brains([0], BrainParams(), Body.of(scenario), SEED),
                     RobotConfig(rid="r00", state_dir=folder, run_id="run-a", resume=resume, steps=steps))


def live_to(node: RobotNode, ticks: tuple[int, ...], checkpoints: tuple[int, ...] = ()) -> None:
    """Step through `ticks` as frames would, keeping a state after each of `checkpoints`."""
    for tick in ticks:
        node.brains.advance_one(tick, 1.5 + tick % 7, 1.5, 0.0, (0, 0, 0, 0), 0.5, False, 0, 0.25)
        node.last_tick = tick
        node._remember(tick)
        if tick in checkpoints:
            node.save_checkpoint(tick)


def kept_on_disk(folder: Path) -> list[int]:
    return [json.loads(str(s["node"]))["last_tick"] for s in checkpoint_slots(folder).records()]


def test_a_robot_keeps_its_states_at_the_last_two_checkpoints(tmp_path: Path) -> None:
    """The world's newest checkpoint on disk is one of the last two it announced (it may die writing
    the last): a robot keeps both, and returns to one of them only."""
    node = lone(tmp_path)
    live_to(node, tuple(range(300)), checkpoints=(99, 199, 299))
    assert kept_on_disk(tmp_path) == [299, 199] and sorted(node.at_checkpoints) == [199, 299]
    assert not node.return_to_checkpoint(99)
    genome_then = node.at_checkpoints[199][0]
    assert node.return_to_checkpoint(199) and node.last_tick == 199 and node.rollbacks == 1
    assert np.array_equal(node.brains.genome[0], genome_then)
    assert sorted(node.at_checkpoints) == [199]  # 299, of the future the world abandoned, is not served to peers
    # saved as its brain at once: a kill now resumes the state it returned to, not the abandoned one
    assert json.loads(str(brain_slots(tmp_path).load()["node"]))["last_tick"] == 199


def test_a_checkpoint_the_world_never_wrote_does_not_push_out_the_one_it_did(tmp_path: Path) -> None:
    """Announced 299 and died before writing it: the robots return to 199. When the replay announces
    299 again and the world dies once more before writing it, 199 must still be there to return to."""
    node = lone(tmp_path)
    live_to(node, tuple(range(300)), checkpoints=(199, 299))
    assert node.return_to_checkpoint(199)
    live_to(node, tuple(range(200, 300)), checkpoints=(299,))
    assert sorted(kept_on_disk(tmp_path)) == [199, 299] and sorted(node.at_checkpoints) == [199, 299]
    assert node.return_to_checkpoint(199) and node.rollbacks == 2


def test_a_fresh_attempt_never_takes_up_an_earlier_attempts_states(tmp_path: Path) -> None:
    """An earlier attempt at the same run (same seed and flags, another fate) left its states in the
    folder: the new attempt, restarted and resumed, neither serves them to peers nor returns to them."""
    earlier = lone(tmp_path)
    live_to(earlier, tuple(range(200)), checkpoints=(199,))
    fresh = lone(tmp_path)
    live_to(fresh, tuple(range(151)), checkpoints=(99,))
    fresh.persist()
    resumed = lone(tmp_path, resume=True)
    resumed._resume()
    assert sorted(kept_on_disk(tmp_path)) == [99, 199]  # both on disk,
    assert sorted(resumed.at_checkpoints) == [99]  # only its own life's taken up
    assert not resumed.return_to_checkpoint(199) and resumed.return_to_checkpoint(99)


def test_a_resumed_robot_serves_its_kept_states_to_peers_that_returned_first(tmp_path: Path) -> None:
    """During the world's replay from tick 200, a peer that returned first asks for this robot's state
    of tick 199 before this robot has had its own frame of tick 200."""
    node = lone(tmp_path)
    live_to(node, tuple(range(230)), checkpoints=(199,))
    node.persist()
    bus = MemoryBus()
    resumed = lone(tmp_path, bus, resume=True)
    resumed._resume()
    assert resumed.last_tick == 229 and 199 not in resumed.history
    resumed.t.queryable(resumed.keys.genome("r00"), resumed._serve_query)
    (reply,) = MemoryTransport(bus).get(f"{resumed.keys.genome('r00')}?tick=199", 1.0)
    state = wire.decode_public(reply.ok, resumed.genes)
    assert state.tick == 199 and np.array_equal(state.genome, node.at_checkpoints[199][0])


def test_the_vanished_worlds_last_frame_does_not_use_up_the_replays_free_pass(tmp_path: Path) -> None:
    """The dead world's last frame, queued behind the one in hand, is taken after the news of its end:
    the restarted world's first frame (a tick already run) must still be taken, and returned to."""
    node = lone(tmp_path)
    live_to(node, tuple(range(230)), checkpoints=(199,))
    node._accept_any_tick = False  # well into the run

    def admit(tick: int) -> wire.Sense | None:
        return node._admit(wire.decode_sense(sense_frame(tick)))

    node._world_seen(False)
    assert admit(230) is not None  # the last frame of the world that died
    node.last_tick = 230
    node._world_seen(True)  # the restarted world's token
    assert admit(200) is not None and node.last_tick == 199 and node.rollbacks == 1
    assert admit(150) is None and node.counters["late_frames"] == 1  # that pass was the one


def test_the_world_puts_its_end_only_once_its_results_are_written(clean: Scenario, tmp_path: Path) -> None:
    """A world that dies between its end and its results would be resumed, and replay its last
    ticks to robots that had all left, finished: so the end mark is on disk first."""
    from swarm.world_files import DONE

    scenario, bus, seen = clean.with_overrides(robots=1), MemoryBus(), []
    world = WorldNode(MemoryTransport(bus), World(scenario, 1),
                      WorldConfig(steps=20, deadline=1.0, start_timeout=START, out=tmp_path / "world"),
                      Genomes(GenomeLayout()))
    robot = RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(scenario), 1),
                      RobotConfig(rid="r00", world_timeout=2))
    watcher = MemoryTransport(bus)
    watcher.subscribe(world.keys.control, lambda key, raw: seen.append(
        (wire.decode_control(raw).cmd, (tmp_path / "world" / DONE).exists())))

    async def go() -> None:
        task = asyncio.create_task(robot.run())
        await asyncio.wait_for(world.run(), 30)
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(go())
    assert ("end", True) in seen and ("end", False) not in seen


def test_only_the_save_on_the_worlds_end_says_the_run_is_over(tmp_path: Path) -> None:
    """r00 saves every 50 ticks, the run's last (99) among them; a resumed robot whose save is of the last
    tick leaves at once, finished. Made before the world's results, such a save would leave a world
    resumed after a power loss with no robot to replay its last ticks to."""
    node = lone(tmp_path, steps=100)
    node._put_act = lambda raw: None
    for tick in range(100):
        node._turn.acquire()  # as a receive thread does before it hands a frame on (_act lets go of it)
        node._act(wire.decode_sense(sense_frame(tick)), [])
    assert node.last_tick == 99
    assert json.loads(str(brain_slots(tmp_path).load()["node"]))["last_tick"] < 99


def test_a_robots_state_at_a_checkpoint_is_on_disk_before_its_act_goes_out(tmp_path: Path) -> None:
    """The world writes its checkpoint once every act of that tick is in: a checkpoint on disk must always find
    its robots' states on disk too, whatever crashes when."""
    node = lone(tmp_path)
    live_to(node, tuple(range(49)))
    on_disk_when_sent: list[list[int]] = []
    node._put_act = lambda payload: on_disk_when_sent.append(kept_on_disk(tmp_path))
    node._turn.acquire()  # as the frame thread holds it: _act lets it go
    node._act(wire.Sense("r00", 49, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, [], checkpoint=True), [])
    assert on_disk_when_sent == [[49]]


def test_the_longest_tick_wait_outlives_a_world_restart(run: tuple[Scenario, RunSpec, str], tmp_path: Path) -> None:
    """summary.json's tick_wait_max_ms was of the world's last process: a stall before a world kill was forgotten,
    and `swarm chaos`'s never_stalled passed a run whose world had waited 1.6 s for a tick (an audit SIGSTOPped the
    world 5 times for 1.6 s, then SIGKILLed it: 55.7 ms; without the kill, 1620 ms). Here a 5 s wait is written
    into the first world's waits before its checkpoint of tick 200, and it crashes at tick 230."""
    scenario, spec, _ = run
    bus = MemoryBus()
    robots = robot_nodes(bus, scenario, spec, tmp_path, resume=False)

    async def go() -> dict[str, Any]:
        robot_tasks = [asyncio.create_task(r.run()) for r in robots]
        first = world_node(bus, scenario, spec, tmp_path / "world", resume=False)
        at_tick(first, 150, lambda: first.tick_wait.append(5.0))  # s: far past any wait of the in-memory swarm
        await crash_at(first, CRASH_AT)
        summary = await asyncio.wait_for(world_node(bus, scenario, spec, tmp_path / "world", resume=True).run(), 60)
        await asyncio.gather(*robot_tasks, return_exceptions=True)
        return summary

    summary = asyncio.run(go())
    assert summary["world_resumes"] == 1 and summary["ticks_run"] < STEPS
    assert summary["tick_wait_max_ms"] >= 5000.0, summary["tick_wait_max_ms"]
