"""The world's real-time mode (--tick-hz) over the in-memory transport: how it counts acts, how it keeps its
clock, and how it stops (docs/protocol.md, "The lockstep tick" and the world's counters)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

import pytest
from memnodes import START

from swarm import wire
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_pace import slip_of
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World

KEYS = wire.Keys("default")
# s a whole in-memory run of a few ticks may take at most: only a hang comes near it on a loaded 2-core machine
WAIT = 20.0
# s a thread's act may take to get in: it is in within a millisecond unless the world holds the acts' lock, which
# it does for a step alone (well under 0.1 s); a longer wait would only slow the test where the act is held back
ACT_IN = 0.5


def world_node(clean: Scenario, robots: int, steps: int, bus: MemoryBus, tick_hz: float | None,
               deadline: float = 0.05) -> WorldNode:
    scenario = clean.with_overrides(robots=robots)
    spec = RunSpec(scenario, BrainParams(), 1, steps)
    return WorldNode(MemoryTransport(bus), World(scenario, 1),
                     WorldConfig(steps=steps, deadline=deadline, tick_hz=tick_hz, start_timeout=START,
                                 config=spec.to_config("memory")), Genomes(GenomeLayout()))


def act(robot: str, tick: int, turn: float = 0.0) -> bytes:
    return wire.encode_act(wire.Act(robot, tick, turn, 1))


def before_advance(world: WorldNode, hook: Callable[[int], None]) -> None:
    """Call `hook(index)` as the world goes to step tick `index`, once its acts were counted."""
    real = world._advance

    def advance(index: int, checkpoint: bool) -> None:
        hook(index)
        real(index, checkpoint)

    world._advance = advance


@pytest.mark.parametrize("tick_hz", [None, 50.0], ids=["lockstep", "realtime"])
def test_an_act_that_comes_as_its_tick_is_given_up_on_is_counted_once(clean: Scenario,
                                                                        tick_hz: float | None) -> None:
    """r00 never answers on its own; its act of tick 1 comes from another thread (a receive thread) once the world
    has counted that tick's missing acts and before it steps. It was counted in acts as well as in acts_missing
    (a 50-robot run at 20 Hz had acts + acts_missing 75 more than frames_sent): each frame a live robot was sent is
    one act, one missing act, or one act lost with a robot that left."""
    bus = MemoryBus()
    # 50 Hz, and a 50 ms deadline: r00 never answers, so each tick is given up on soon
    world = world_node(clean, robots=1, steps=3, bus=bus, tick_hz=tick_hz)
    robot = MemoryTransport(bus)

    def late_act(index: int) -> None:
        if index == 1:
            sender = threading.Thread(target=robot.put, args=(KEYS.act("r00"), act("r00", 1, 0.3)))
            sender.start()
            sender.join(ACT_IN)

    before_advance(world, late_act)
    robot.token(KEYS.alive_robot("r00"))
    asyncio.run(asyncio.wait_for(world.run(), WAIT))
    c = world.counters
    assert c["frames_sent"] == 3
    assert c["acts"] + c["acts_missing"] + c["acts_lost_robot_left"] == c["frames_sent"], c
    assert c["acts_missing"] == 3 and c["acts_late"] == 1


def test_a_stop_during_a_slow_real_time_tick_ends_that_tick_at_once(clean: Scenario) -> None:
    """At --tick-hz 0.1 the world slept out its 10 s tick before it saw a Ctrl-C: `swarm run` gives it 1.5 s
    (WORLD_STOP_FIRST) and its robots 3 s more, then SIGKILLs it, and the run was left with no summary.json and
    no checkpoint of the tick it stopped at. It ends the tick in hand (r00 has acted on it) and stops."""
    bus = MemoryBus()
    world = world_node(clean, robots=1, steps=5, bus=bus, tick_hz=0.1)  # 10 s a tick: far past STOPS_WITHIN
    robot = MemoryTransport(bus)
    robot.subscribe(KEYS.sense("r00"),
                    lambda key, payload: robot.put(KEYS.act("r00"), act("r00", wire.decode_sense(payload).tick)))
    robot.token(KEYS.alive_robot("r00"))
    stops_within = 1.0  # s: under WORLD_STOP_FIRST (1.5 s); an in-memory world stops in milliseconds

    async def go() -> float:
        loop = asyncio.get_running_loop()
        task = asyncio.create_task(world.run())
        while world.counters["frames_sent"] < 1 and not task.done():
            await asyncio.sleep(0.005)  # s between looks: the first frame goes out at once
        world.stop()
        began = loop.time()
        await asyncio.wait_for(task, WAIT)
        return loop.time() - began

    took = asyncio.run(go())
    assert took < stops_within
    assert world.world.tick == 1 and world.counters["acts"] == 1 and world.counters["acts_missing"] == 0


def test_a_stop_in_the_middle_of_a_real_time_tick_still_takes_the_acts_on_their_way(clean: Scenario) -> None:
    """A Ctrl-C between a tick's frames and its robots' acts ended the tick at once and counted those acts as
    missed, and the end's note then said acts were missed. r00 acts 0.2 s after its frame (a robot under load);
    the stop comes in between."""
    bus = MemoryBus()
    world = world_node(clean, robots=1, steps=5, bus=bus, tick_hz=0.1)  # 10 s a tick: the stop lands inside it
    robot = MemoryTransport(bus)
    answer_after = 0.2  # s: well after the stop, well within the world's STOP_ACTS_WAIT (0.5 s)

    def on_frame(key: str, payload: bytes) -> None:
        tick = wire.decode_sense(payload).tick
        threading.Timer(answer_after, robot.put, args=(KEYS.act("r00"), act("r00", tick))).start()

    robot.subscribe(KEYS.sense("r00"), on_frame)
    robot.token(KEYS.alive_robot("r00"))

    async def go() -> None:
        task = asyncio.create_task(world.run())
        while world.counters["frames_sent"] < 1 and not task.done():
            await asyncio.sleep(0.005)  # s between looks: the first frame goes out at once
        world.stop()
        await asyncio.wait_for(task, WAIT)

    asyncio.run(go())
    assert world.world.tick == 1 and world.counters["acts"] == 1 and world.counters["acts_missing"] == 0


def test_a_world_behind_its_clock_starts_it_over_and_does_not_owe_it_ticks(clean: Scenario) -> None:
    """A world stalled for 0.5 s at 20 Hz (a checkpoint, a loaded machine, a SIGSTOP) ran the 10 ticks it owed
    back to back, each given up on as soon as its frames were out: every robot missed all of them (9% of one
    run's acts, from a 4.4 s stall at its start), and its ticks/s still read 20.0. It starts its clock over
    instead, each tick keeps at least half its period for the robots to answer, and the slip is counted."""
    bus = MemoryBus()
    period, stall = 0.05, 0.5  # s: 20 Hz, as the README's runs; a stall of 10 ticks, well past any scheduling jitter
    world = world_node(clean, robots=1, steps=8, bus=bus, tick_hz=1 / period)
    robot, sent = MemoryTransport(bus), []
    robot.subscribe(KEYS.sense("r00"), lambda key, payload: sent.append(world._loop.time()))
    robot.token(KEYS.alive_robot("r00"))
    before_advance(world, lambda index: index == 2 and time.sleep(stall))  # the loop, stalled before tick 2's step
    asyncio.run(asyncio.wait_for(world.run(), WAIT))
    gaps = [b - a for a, b in zip(sent[3:], sent[4:], strict=False)]  # between the ticks after the stall
    assert len(sent) == 8 and min(gaps) > period / 4, gaps  # a quarter: half a period, less a loaded machine's jitter
    assert world.counters["clock_slips"] >= 1 and world.counters["clock_slipped_ms"] >= stall * 1e3 * 0.9
    assert max(world.lateness) >= stall * 0.9  # the stall is in lateness_max_ms still (swarm chaos's never_stalled)


def test_the_missing_fraction_is_of_the_acts_asked_for_not_of_every_robot_every_tick(clean: Scenario) -> None:
    """r01 never comes (parked the whole run) and r00 never answers: every act the world asked for was missed,
    which the summary gave as 0.5, counting r01's ticks, where no frame went out, as acts not missed."""
    bus = MemoryBus()
    world = world_node(clean, robots=2, steps=4, bus=bus, tick_hz=50.0)
    world.cfg.start_timeout = 0.2  # s: the world starts without r01 soon
    robot = MemoryTransport(bus)
    robot.token(KEYS.alive_robot("r00"))
    summary = asyncio.run(asyncio.wait_for(world.run(), WAIT))
    assert world.counters["frames_sent"] == 4 and world.counters["acts_missing"] == 4
    assert summary["missing_fraction"] == 1.0


def test_a_high_rates_timer_grain_is_not_taken_for_a_stall() -> None:
    """With half a period alone, the event loop's own wake-up lateness (about 1 ms) slipped nearly every tick of
    --tick-hz 500 (period 2 ms): 726 slips in 3000 ticks and 363 ticks/s, where catching up kept 500."""
    assert slip_of(0.0015, 1 / 500) == 0.0 and slip_of(0.0008, 1 / 1000) == 0.0  # a timer's grain: caught up
    assert slip_of(0.030, 1 / 500) == 0.030  # a stall (a 30 ms checkpoint): the clock starts over
    assert slip_of(0.020, 1 / 20) == 0.0 and slip_of(0.026, 1 / 20) == 0.026  # 20 Hz: half its 50 ms period
