"""The world's and the robots' rules for what they take from the wire, one rule a test, over the in-memory
transport: an act of the wrong robot or of a future tick, a deadline missed, a stale wake-up, a bad token,
a genome reply of another robot, an error reply, and the genome queryable's answers (docs/protocol.md)."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import numpy as np
from memnodes import DEADLINE, SETTLE, START, sense_frame

from swarm import wire
from swarm.brain import Body, Brains
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.recorder import Recorder
from swarm.robot_service import RobotConfig, RobotNode
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport, Query
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World

KEYS = wire.Keys("default")
WAIT = 5.0  # s at most for an act the in-memory bus delivers in well under 1 ms: only a hang hits it


def world_node(clean: Scenario, robots: int, steps: int = 100, bus: MemoryBus | None = None) -> WorldNode:
    scenario = clean.with_overrides(robots=robots)
    spec = RunSpec(scenario, BrainParams(), 1, steps)
    return WorldNode(MemoryTransport(bus or MemoryBus()), World(scenario, 1),
                     WorldConfig(steps=steps, deadline=DEADLINE, start_timeout=START,
                                 config=spec.to_config("memory")), Genomes(GenomeLayout()))


def act(robot: str, tick: int, turn: float = 0.0) -> bytes:
    return wire.encode_act(wire.Act(robot, tick, turn, 1))


# ----------------------------------------------------------------- the world's acts
def test_an_act_naming_another_robot_on_this_robots_key_is_rejected_not_counted(clean: Scenario) -> None:
    world = world_node(clean, robots=2)
    world._on_act(KEYS.act("r00"), act("r01", 0, 0.4))
    assert world.rejects["act"] == 1
    assert world.counters["acts"] == 0 and world.counters["acts_late"] == 0
    assert world.act_tick.tolist() == [-1, -1] and world.turn.tolist() == [0.0, 0.0]


def test_an_act_for_a_tick_never_sent_is_rejected_and_the_robots_real_act_still_counts(clean: Scenario) -> None:
    world = world_node(clean, robots=1)

    async def go() -> None:
        world._loop, world._all_in = asyncio.get_running_loop(), asyncio.Event()  # as run() sets them
        world._await_acts(world.world.tick, [0])
        world._on_act(KEYS.act("r00"), act("r00", world.world.tick + 5))
        assert world.rejects["act"] == 1 and not world.pending ^ {0}
        world._on_act(KEYS.act("r00"), act("r00", world.world.tick, 0.4))
        await asyncio.sleep(0)  # the wake-up _settle scheduled on the loop
        assert world._all_in.is_set()

    asyncio.run(go())
    assert world.counters["acts"] == 1 and world.counters["acts_late"] == 0
    assert world.turn.tolist() == [0.4]


def test_a_stale_tick_complete_for_an_earlier_tick_does_not_wake_the_loop(clean: Scenario) -> None:
    world = world_node(clean, robots=1)

    async def go() -> None:
        world._all_in = asyncio.Event()
        world._waiting_tick = 5
        world._tick_complete(4)  # tick 4's last act, come in as its deadline gave up on it
        assert not world._all_in.is_set()
        world._tick_complete(5)
        assert world._all_in.is_set()

    asyncio.run(go())


def test_a_robot_missing_one_deadline_is_counted_missing_and_keeps_its_heading(clean: Scenario) -> None:
    """A fake r00 acts on every frame but tick 1's, always turning: tick 1 waits out its deadline, counts
    one act missing, and steps the robot with turn 0 (not its act of tick 0 again)."""
    bus = MemoryBus()
    world = world_node(clean, robots=1, steps=3, bus=bus)
    robot, headings = MemoryTransport(bus), {}

    def on_sense(key: str, payload: bytes) -> None:
        frame = wire.decode_sense(payload)
        headings[frame.tick] = frame.heading
        if frame.tick != 1:
            robot.put(KEYS.act("r00"), act("r00", frame.tick, 0.3))

    robot.subscribe(KEYS.sense("r00"), on_sense)
    robot.token(KEYS.alive_robot("r00"))
    asyncio.run(asyncio.wait_for(world.run(), WAIT + DEADLINE))
    assert world.counters["acts_missing"] == 1 and world.missing_ticks == [(1, 1)]
    assert world.counters["acts"] == 2
    assert headings[1] != headings[0]  # tick 0's act did steer it
    assert headings[2] == headings[1]  # tick 1 had no act: no turn


def test_a_bad_robot_token_is_rejected_once_when_it_appears_not_again_when_it_vanishes(clean: Scenario) -> None:
    world = world_node(clean, robots=2)
    for key in (KEYS.alive_robot("r07"), "asico/default/alive/robot/not a robot!"):
        world._on_alive(key, True)
        world._on_alive(key, False)
    assert world.rejects["alive"] == 2 and world.counters["tokens_unknown_robot"] == 4
    assert not world.present


def test_a_token_whose_key_only_intersects_a_robots_is_no_robots(clean: Scenario) -> None:
    """Zenoh hands the world's `alive/robot/*` a token on any key that intersects it, with that key: a stray's
    `alive/robot/r01/**` made the world wait 2 s a tick for an r01 that was not there, and its end parked the
    real r01 (a user's audit). Only the key `alive/robot/<id>` itself is robot <id>'s."""
    world = world_node(clean, robots=2)
    keys = ["asico/default/alive/robot/r01/**", "asico/default/*/robot/r01", "asico/default/**/robot/r00",
            "asico/default/alive/robot/r00/x"]
    for key in keys:
        world._on_alive(key, True)
    assert not world.present and world.counters["robots_joined"] == 0 and world.rejects["alive"] == len(keys)
    world._on_alive(KEYS.alive_robot("r01"), True)
    for key in keys:  # nor does its end part a robot that is there
        world._on_alive(key, False)
    assert world.present == {1} and world.counters["robots_left"] == 0


# ----------------------------------------------------------------- a robot's genome queries
def robot_node(clean: Scenario, bus: MemoryBus) -> RobotNode:
    # query_timeout 0.5 s: how long a retried query could go on asking; an answered one ends at once
    return RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1),
                     RobotConfig(rid="r00", world_timeout=60, query_timeout=0.5))


def meet_r01(clean: Scenario, answer: object) -> RobotNode:
    """r00, sent a frame of tick 0 that met r01, whose genome queryable is `answer`; returns once r00 acted."""
    bus = MemoryBus()
    node, world = robot_node(clean, bus), MemoryTransport(bus)
    acted = threading.Event()

    async def go() -> None:
        world.subscribe(KEYS.act("r00"), lambda key, payload: acted.set())
        world.queryable(KEYS.genome("r01"), answer)
        world.token(KEYS.alive_world)
        task = asyncio.create_task(node.run())
        await asyncio.sleep(2 * SETTLE)
        world.put(KEYS.sense("r00"), wire.encode_sense(wire.Sense("r00", 0, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False,
                                                                  0, 0.0, ["r01"])))
        assert await asyncio.get_running_loop().run_in_executor(None, acted.wait, WAIT)
        await asyncio.sleep(2 * SETTLE)  # for any retry that should not happen
        node.stop()
        await asyncio.wait_for(task, WAIT)

    asyncio.run(go())
    return node


def test_a_genome_reply_naming_another_robot_is_rejected_and_the_query_fails(clean: Scenario) -> None:
    genes = GenomeLayout().size

    def impostor(q: Query) -> None:
        q.reply(q.key, wire.encode_public(wire.PublicState("r02", -1, np.zeros(genes), 0.5, "x")))
        q.finish()

    node = meet_r01(clean, impostor)
    assert node.rejects["public"] == 1
    assert node.counters["queries_failed"] == 1 and node.peers_answered.get("r01", 0) == 0
    assert node.peers_unanswered == {"r01": 1}  # which peer, for a run's summary (genome_peers_unanswered)


def test_an_error_reply_is_not_retried_and_the_query_fails(clean: Scenario) -> None:
    def no_state(q: Query) -> None:
        q.reply_err(b"no public state for tick -1")
        q.finish()

    node = meet_r01(clean, no_state)
    assert node.counters["queries_retried"] == 0 and node.counters["queries_failed"] == 1
    assert node.rejects["public"] == 0  # an error reply is skipped, not rejected


def test_the_genome_queryable_answers_the_newest_state_without_a_tick_and_an_error_for_one_not_kept(
        clean: Scenario) -> None:
    bus = MemoryBus()
    node, world = robot_node(clean, bus), MemoryTransport(bus)
    acts: list[int] = []

    async def go() -> tuple[list, list]:
        world.subscribe(KEYS.act("r00"), lambda key, payload: acts.append(wire.decode_act(payload).tick))
        world.token(KEYS.alive_world)
        task = asyncio.create_task(node.run())
        await asyncio.sleep(2 * SETTLE)
        for tick in range(3):
            world.put(KEYS.sense("r00"), sense_frame(tick))  # no meeting: handled on this thread, at once
        loop = asyncio.get_running_loop()
        newest = await loop.run_in_executor(None, world.get, KEYS.genome("r00"), WAIT)
        missing = await loop.run_in_executor(None, world.get, KEYS.genome("r00") + "?tick=50", WAIT)
        node.stop()
        await asyncio.wait_for(task, WAIT)
        return newest, missing

    newest, missing = asyncio.run(go())
    assert acts == [0, 1, 2]
    assert len(newest) == 1 and wire.decode_public(newest[0].ok, node.genes).tick == 2
    assert len(missing) == 1 and missing[0].ok is None and missing[0].err == b"no public state for tick 50"
    assert node.counters["queries_missing"] == 1 and node.counters["queries_served"] == 1


def test_the_world_checkpoints_every_n_ticks_but_never_on_the_runs_last(clean: Scenario, tmp_path: Path) -> None:
    """A robot's save of the last tick says the run is over; a checkpoint there would have nothing to resume."""
    scenario = clean.with_overrides(robots=1)
    spec = RunSpec(scenario, BrainParams(), 1, 300)
    world = WorldNode(MemoryTransport(MemoryBus()), World(scenario, 1),
                      WorldConfig(steps=300, out=tmp_path, checkpoint_every=100, checkpoint_min_seconds=0,
                                  config=spec.to_config("memory")), Genomes(GenomeLayout()))
    assert [t for t in range(300) if world._checkpoint_due(t)] == [99, 199]  # not 299, the run's last


def test_a_frame_never_overtakes_one_already_waiting_in_the_inbox(clean: Scenario) -> None:
    node = robot_node(clean, MemoryBus())  # no frame thread: a frame is taken only by _on_sense itself
    acts: list[bytes] = []
    node._put_act = acts.append
    node.frames.push_threadsafe(wire.decode_sense(sense_frame(0)))  # waiting for the frame thread
    node._on_sense("sense", sense_frame(1))  # the gate open and nobody's turn: yet 0 goes first
    assert acts == [] and [f.tick for f in node.frames.items] == [0, 1]


def test_a_robot_whose_world_is_there_but_silent_does_not_give_up(clean: Scenario) -> None:
    """A world holding its clock (no robot yet, a restart replaying) sends no frame for a while: its token says
    it is there, and only a world gone for --world-timeout makes a robot give up."""
    bus = MemoryBus()
    # world_timeout 1 s: the quiet below (3 s) is three of them, and the watch looks every 0.25 s
    node = RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1),
                     RobotConfig(rid="r00", world_timeout=1))
    world = MemoryTransport(bus)

    async def go() -> bool:
        world.token(KEYS.alive_world)
        task = asyncio.create_task(node.run())
        await asyncio.sleep(3.0)
        gave_up = node.gave_up
        node.stop()
        await asyncio.wait_for(task, WAIT)
        return gave_up

    assert asyncio.run(go()) is False


def test_a_meeting_whose_query_never_ends_is_carried_on_by_the_watchdog(clean: Scenario) -> None:
    """Zenoh ends every query; a transport that lost one must not hold the robot's frame for ever."""

    class Lost(MemoryTransport):
        def query(self, *args: object, **kwargs: object) -> None:  # no reply, no end
            pass

    bus = MemoryBus()
    # query_timeout 0.5 s: the watchdog forces a meeting after it and 1 s more, and looks every 0.25 s
    node = RobotNode(Lost(bus), Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1),
                     RobotConfig(rid="r00", world_timeout=60, query_timeout=0.5))
    world = MemoryTransport(bus)
    acts: list[int] = []
    frame = wire.Sense("r00", 0, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, ["r01"])

    async def go() -> None:
        world.subscribe(KEYS.act("r00"), lambda key, payload: acts.append(wire.decode_act(payload).tick))
        world.token(KEYS.alive_world)
        task = asyncio.create_task(node.run())
        await asyncio.sleep(2 * SETTLE)
        world.put(KEYS.sense("r00"), wire.encode_sense(frame))
        for _ in range(int(WAIT / 0.05)):
            if acts:
                break
            await asyncio.sleep(0.05)
        node.stop()
        await asyncio.wait_for(task, WAIT)

    asyncio.run(go())
    assert acts == [0] and node.counters["queries_failed"] == 1  # carried on without the peer, counted


def test_a_resumed_world_does_not_count_or_say_again_another_world_it_had_seen(clean: Scenario,
                                                                               tmp_path: Path) -> None:
    """Each other world of the swarm is counted and said once a run: a restart that forgot them said each again."""
    scenario = clean.with_overrides(robots=2)

    def world(resume: bool) -> WorldNode:
        cfg = WorldConfig(steps=100, out=tmp_path, resume=resume, run_id="run-a")
        node = WorldNode(MemoryTransport(MemoryBus()), World(scenario, 1), cfg, Genomes(GenomeLayout()))
        node.recorder = Recorder(tmp_path, node.world, 100, cfg.log_every, cfg.config, node.genomes)  # as run() does
        node.recorder.begin(node.empty_robots)
        return node

    other = wire.Keys("default").alive_world_instance("00000000000000aa")
    first = world(resume=False)
    first._on_world_instance(other, True)
    first._checkpoint()
    again = world(resume=True)
    again._resume()
    again._on_world_instance(other, True)
    assert again.counters["other_worlds_seen"] == 1 and again._other_worlds == {other}


class GoneAsker(Query):
    """A query whose asker gave up: every reply raises, as a Zenoh reply to a dropped query does."""

    def __init__(self, parameters: str = "") -> None:
        self.key, self.parameters, self.finished = KEYS.genome("r00"), parameters, False

    def reply(self, key: str, payload: bytes) -> None:
        raise RuntimeError("query dropped")

    def reply_err(self, payload: bytes) -> None:
        raise RuntimeError("query dropped")

    def finish(self) -> None:
        self.finished = True


def test_a_reply_that_cannot_go_out_counts_as_unserved_not_as_a_failed_meeting(clean: Scenario) -> None:
    node = robot_node(clean, MemoryBus())
    genome, utility, name = node.brains.public(0)
    node.history[4] = (genome, utility, name)
    asked = GoneAsker("tick=4")
    node._serve_query(asked)
    assert asked.finished and node.counters["queries_unserved"] == 1
    assert node.counters["queries_failed"] == 0 and node.counters["queries_served"] == 0  # summed as meetings
