"""World and robot node logic over the in-memory transport: no network, no processes."""

import asyncio
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from memnodes import DEADLINE, POLL, SETTLE, START, lone_robot, run_on_bus

from swarm import wire
from swarm.brain import Body, Brains
from swarm.engine import simulate
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.transport import MemoryBus, MemoryTransport, Reply, key_matches
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World


def test_key_matching_follows_zenoh_wildcards() -> None:
    assert key_matches("asico/s/robot/*/act", "asico/s/robot/r01/act")
    assert not key_matches("asico/s/robot/*/act", "asico/s/robot/r01/sense")
    assert key_matches("asico/**", "asico/s/robot/r01/act")
    assert not key_matches("asico/s/*", "asico/s/robot/r01")


def test_world_and_robot_nodes_reproduce_the_embedded_trace(clean: Scenario, tmp_path: Path) -> None:
    scenario = clean.with_overrides(robots=6)
    params = BrainParams()
    embedded = simulate(scenario, params, seed=4, steps=400)
    summary, world, robots = asyncio.run(run_on_bus(scenario, params, 4, 400, tmp_path))
    assert summary["trace_sha256"] == embedded["trace_sha256"]
    assert world.counters["acts_missing"] == 0 and world.counters["acts"] == 6 * 400
    assert sum(r.counters["queries_made"] for r in robots) > 0
    assert sum(r.counters["queries_failed"] for r in robots) == 0
    served = sum(r.counters["queries_served"] for r in robots)
    assert served == sum(r.counters["queries_made"] for r in robots)
    assert set(world.received_by_kind) == {"act", "alive"}  # the world never saw a genome
    # and writes none: a genomes_end.npz of 0 rows was there beside a bare world's results (a user's audit)
    assert summary["robots_reporting"] == 0 and not (tmp_path / "world" / "genomes_end.npz").exists()


def test_a_robot_that_leaves_is_parked_and_the_world_carries_on(clean: Scenario, tmp_path: Path) -> None:
    scenario = clean.with_overrides(robots=4)
    summary, world, robots = asyncio.run(run_on_bus(scenario, BrainParams(), 2, 200, tmp_path, kill=(50, 1)))
    assert summary["ticks_run"] == 200
    assert not world.world.active[1] and world.counters["robots_left"] == 1
    assert world.counters["acts_missing"] <= 1  # at most the tick it vanished in
    # never two deadlines: one, and up to 0.5 s of this process descheduled mid-tick (a loaded machine; at 0.2 s,
    # one such pause in any of the 200 ticks failed it), where a deadline not kept waits the lease or for ever
    assert max(world.tick_wait) < 2 * DEADLINE


def test_bad_payloads_are_counted_and_dropped(clean: Scenario, tmp_path: Path) -> None:
    node, attacker = lone_robot(clean, world_timeout=0.5)  # no world here: it may give up soon
    keys = wire.Keys("default")

    async def go() -> list[Reply]:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(SETTLE)
        for junk in [b"", b"\x00garbage", np.arange(5).tobytes(), wire.encode_act(wire.Act("r00", 0, 0.0, 1))]:
            attacker.put(keys.sense("r00"), junk)
            attacker.put(keys.control, junk)
        replies = await asyncio.get_running_loop().run_in_executor(
            None, attacker.get, keys.genome("r00") + "?tick=nonsense", 1.0)
        await asyncio.sleep(SETTLE)
        node.stop()
        await task
        return replies

    replies = asyncio.run(go())
    assert node.rejects["sense"] == 4 and node.rejects["control"] == 4
    assert node.rejects["genome_query"] == 1 and replies and replies[0].err is not None
    assert node.counters["frames"] == 0


def test_thread_inbox_keeps_order_drops_the_oldest_and_times_out() -> None:
    import threading

    from swarm.transport import ThreadInbox

    inbox = ThreadInbox(maxsize=3)
    for i in range(5):
        inbox.push_threadsafe(i)
    assert inbox.dropped == 2 and [inbox.get(0.1) for _ in range(3)] == [2, 3, 4]
    with pytest.raises(TimeoutError):
        inbox.get(0.05)  # empty: gives up after the timeout
    got = []
    reader = threading.Thread(target=lambda: got.extend(inbox.get(2.0) for _ in range(2)))
    reader.start()
    inbox.push_threadsafe("a")  # from another thread, as Zenoh's receive threads do
    inbox.push_threadsafe("b")
    reader.join(3.0)
    assert got == ["a", "b"]


def test_a_frame_handler_failing_on_a_receive_thread_fails_the_robot(clean: Scenario) -> None:
    """Frames without meetings are handled on the transport's thread; an error there must not vanish
    into the transport's callback machinery: run() raises it, so the process fails and is restarted."""

    node, world = lone_robot(clean, world_timeout=5)
    keys = wire.Keys("default")

    def broken(frame: wire.Sense) -> tuple[float, int]:
        raise RuntimeError("brain fault")

    node.step = broken

    async def go() -> None:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(SETTLE)
        world.put(keys.sense("r00"), wire.encode_sense(wire.Sense("r00", 0, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0,
                                                                  False, 0, 0.0, [])))
        await asyncio.wait_for(task, 5)

    with pytest.raises(RuntimeError, match="brain fault"):
        asyncio.run(go())


def test_a_meeting_carries_on_once_when_its_last_query_ends_or_when_forced() -> None:
    from swarm.meetings import Meeting

    carried: list = []
    m = Meeting("frame", ["r01", "r02"], carried.append)
    m.end(0)
    m.end(0)  # a query's second end (its answer, then Zenoh's end) is not another query's
    assert carried == [] and not m.overdue(10.0)  # one of two queries still out
    m.end(1)
    assert carried == [m] and m.finished
    assert not m.force() and carried == [m]  # already carried on: the watchdog does nothing
    stuck = Meeting("frame", ["r01"], carried.append)
    assert stuck.overdue(-1.0)  # past any deadline, and not finished
    assert stuck.force() and carried == [m, stuck]
    stuck.end(0)  # the query's end, after all: not carried on twice
    assert carried == [m, stuck]


def test_a_meeting_keeps_each_peers_first_answer_and_none_once_it_carried_on() -> None:
    from swarm.meetings import Meeting

    m = Meeting("frame", ["r01", "r02"], lambda _: None)
    assert m.answer(0, "first") and not m.answer(0, "second")
    m.end(1)  # r02's query ended with nothing
    assert not m.answer(1, "too late for its query")
    m.end(0)
    assert m.finished and m.answers == ["first", None]
    forced = Meeting("frame", ["r01"], lambda _: None)
    forced.force()
    assert not forced.answer(0, "after the watchdog") and forced.answers == [None]


def test_a_robot_that_leaves_while_the_membership_check_is_answered_stays_out(clean: Scenario) -> None:
    """The world's membership check (a liveliness query every 0.5 s) may answer with a token that vanished
    meanwhile; the robot must not be taken back, or the world waits a deadline for it every tick."""
    scenario = clean.with_overrides(robots=2)
    bus = MemoryBus()
    world = WorldNode(MemoryTransport(bus), World(scenario, 1),
                      WorldConfig(steps=100_000, deadline=0.3, start_timeout=START), Genomes(GenomeLayout()))
    robots = [RobotNode(MemoryTransport(bus), Brains([i], BrainParams(), Body.of(scenario), 1),
                        RobotConfig(rid=wire.robot_id(i, 2), world_timeout=30)) for i in range(2)]
    real_alive_now, armed = world.t.alive_now, []

    def alive_now(expr: str, timeout: float, on_key: Callable[[str], None], on_done: Callable[[], None]) -> None:
        def done() -> None:
            if armed:  # r01 dies after its token went into the answer, before the answer is read
                armed.clear()
                robots[1].t.close()
            on_done()
        real_alive_now(expr, timeout, on_key, done)

    world.t.alive_now = alive_now

    async def go() -> None:
        tasks = [asyncio.create_task(r.run()) for r in robots]
        world_task = asyncio.create_task(world.run())
        while world.world.tick < 20:
            await asyncio.sleep(POLL)
        armed.append(True)
        while armed:
            await asyncio.sleep(POLL)
        await asyncio.sleep(1.5)  # three more membership checks (every 0.5 s): none may take r01 back
        world.stop()
        robots[0].stop()
        tasks[1].cancel()  # its transport is closed, as a dead process's: it hears no end
        await asyncio.gather(world_task, *tasks, return_exceptions=True)

    asyncio.run(go())
    assert world.present == {0} and world.counters["robots_left"] == 1
    assert world.counters["robots_reconciled"] == 0


def test_watch_draws_any_world_frame_the_wire_admits(clean: Scenario) -> None:
    """`swarm watch` on a well-formed frame with no cells and an arena 2**40 rows high (the wire bounds
    sizes only loosely): one screenful, no ZeroDivisionError, no terabyte of rows."""
    from swarm.watch import MAX_ROWS, Watcher

    bus = MemoryBus()
    watcher, world = Watcher(MemoryTransport(bus), "default"), MemoryTransport(bus)
    frame = wire.WorldFrame(tick=3, steps=10, total_dirt=5.0, cells=0, width=10, height=2**40, robots=["r00", "r01"],
                            pos=np.array([[5.0, 1e12], [-3.0, -7.0]]), active=np.array([True, False]))
    world.put(wire.Keys("default").observe_world, wire.encode_world(frame))
    view = watcher.render()
    assert "tick 3/10" in view and len(view.splitlines()) <= MAX_ROWS + 10
    watcher.close()


def test_a_frame_for_another_robot_is_rejected_and_an_old_tick_is_late(clean: Scenario) -> None:
    """The node's own checks, without the injector: a sense for another robot (a bad route, a foreign
    robot) is a rejected payload; a tick already answered is a late frame. Neither moves the brain."""
    node, world = lone_robot(clean, world_timeout=60)
    keys = wire.Keys("default")

    def frame(rid: str, t: int) -> bytes:
        return wire.encode_sense(wire.Sense(rid, t, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, []))

    async def go() -> None:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(SETTLE)
        world.put(keys.sense("r00"), frame("r01", 0))  # on r00's key, but for r01
        world.put(keys.sense("r00"), frame("r00", 5))
        world.put(keys.sense("r00"), frame("r00", 5))  # again
        world.put(keys.sense("r00"), frame("r00", 3))  # older
        await asyncio.sleep(2 * SETTLE)  # every frame handled
        node.stop()
        await asyncio.wait_for(task, 5)

    asyncio.run(go())
    assert node.rejects["sense"] == 1 and node.counters["frames"] == 1 and node.counters["late_frames"] == 2
    assert node.last_tick == 5 and int(node.brains.age[0]) == 1


def test_the_world_counts_tokens_and_acts_of_robots_not_in_its_swarm_apart(clean: Scenario, tmp_path: Path) -> None:
    scenario = clean.with_overrides(robots=2)
    bus = MemoryBus()
    world = WorldNode(MemoryTransport(bus), World(scenario, 1),
                      WorldConfig(steps=200, deadline=DEADLINE, start_timeout=START), Genomes(GenomeLayout()))
    robots = [RobotNode(MemoryTransport(bus), Brains([i], BrainParams(), Body.of(scenario), 1),
                        RobotConfig(rid=wire.robot_id(i, 2), world_timeout=2)) for i in range(2)]
    stranger, keys = MemoryTransport(bus), wire.Keys("default")

    async def go() -> dict[str, Any]:
        tasks = [asyncio.create_task(r.run()) for r in robots]
        world_task = asyncio.create_task(world.run())
        while world.world.tick < 20:
            await asyncio.sleep(POLL)
        token = stranger.token(keys.alive_robot("r99"))  # r99: not one of r00, r01
        stranger.put(keys.act("r99"), wire.encode_act(wire.Act("r99", 20, 0.0, 1)))
        summary = await world_task
        token.close()
        await asyncio.gather(*tasks, return_exceptions=True)
        return summary

    summary = asyncio.run(go())
    assert summary["world_counters"]["tokens_unknown_robot"] == 1
    assert summary["world_counters"]["acts_unknown_robot"] == 1 and summary["ticks_run"] == 200


def test_a_second_act_of_one_robot_for_one_tick_is_counted_apart_and_not_taken(
        clean: Scenario, caplog: pytest.LogCaptureFixture) -> None:
    """A copy or a replay of an act is no act: `acts` would pass `frames_sent`, and a replay of another
    turn would change the tick's move after the fact."""
    world = WorldNode(MemoryTransport(MemoryBus()), World(clean.with_overrides(robots=2), 1), WorldConfig(steps=10),
                      Genomes(GenomeLayout()))
    key = world.keys.act("r00")
    world._all_in = asyncio.Event()  # as run() sets it, and tick 0 awaited as it sends its frames
    world._await_acts(0, [0, 1])
    world._on_act(key, wire.encode_act(wire.Act("r00", 0, 0.25, 1)))
    world._on_act(key, wire.encode_act(wire.Act("r00", 0, 0.25, 1)))  # a copy
    world._on_act(key, wire.encode_act(wire.Act("r00", 0, -0.5, 2)))  # another act of the same tick
    assert world.counters["acts"] == 1 and world.counters["acts_duplicate"] == 2
    assert world.turn[0] == 0.25 and world.tool[0] == 1
    world.world.tick = 1  # tick 1 in hand, and robot r01's act for tick 0 comes only now: lockstep keeps its heading
    world._on_act(world.keys.act("r01"), wire.encode_act(wire.Act("r01", 0, 0.5, 2)))
    assert world.counters["acts_late"] == 1 and world.turn[1] == 0.0 and world.tool[1] == 1
    said = [r.getMessage() for r in caplog.records if "acted twice" in r.getMessage()]
    assert said == ["robot r00 acted twice for tick 0: two processes may run as r00 (on two hosts?), and then the "
                    "run is no longer its seed's; stop one of them"]  # once, for two copies


def test_a_world_says_when_another_world_of_its_swarm_is_on_the_network(clean: Scenario,
                                                                        caplog: pytest.LogCaptureFixture) -> None:
    """Two worlds of one swarm split its robots, and each waited for the ones the other took, without a word
    (a user's audit): both share the `alive/world` key, so each also declares a token of its own."""
    bus = MemoryBus()

    def world() -> WorldNode:
        return WorldNode(MemoryTransport(bus), World(clean.with_overrides(robots=1), 1),
                         WorldConfig(steps=50, deadline=DEADLINE, start_timeout=START), Genomes(GenomeLayout()))

    first, second = world(), world()

    async def go() -> None:
        tasks = [asyncio.create_task(w.run()) for w in (first, second)]
        await asyncio.sleep(SETTLE)
        for w in (first, second):
            w.stop()
        await asyncio.gather(*tasks)

    asyncio.run(go())
    assert first.counters["other_worlds_seen"] == second.counters["other_worlds_seen"] == 1  # not its own token
    said = [r.getMessage() for r in caplog.records if "another world of swarm" in r.getMessage()]
    assert len(said) == 2 and all("give each run its own --swarm" in line for line in said)
    keys = wire.Keys("default")
    first._on_world_instance(keys.alive_world_instance("not-an-instance"), True)
    for i in range(20):  # a flood of made-up worlds: a few named and kept (they go in every checkpoint), no more
        first._on_world_instance(keys.alive_world_instance(f"{i:016x}"), True)
    assert first.counters["other_worlds_seen"] == 8 and len(first._other_worlds) == 8
    assert first.rejects["alive"] == 1 + 13


def test_a_status_that_cannot_be_published_is_counted_said_once_and_still_written(
        clean: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A status is best-effort on the wire, but its failure is not silent, and the row is still kept."""
    node, _ = lone_robot(clean, world_timeout=60)
    node.cfg.state_dir = tmp_path

    def refuse(key: str, payload: bytes) -> None:
        raise RuntimeError("session closed")

    node.t.put = refuse
    node.publish_status()
    node.publish_status(final=True)
    rows = (tmp_path / "status.jsonl").read_text().splitlines()
    said = [line for line in capsys.readouterr().err.splitlines() if "could not publish its status" in line]
    assert len(rows) == 2 and node.counters["status_puts_failed"] == 2
    assert len(said) == 1 and "RuntimeError: session closed" in said[0]


def test_a_peer_not_reachable_yet_is_asked_again_within_the_query_timeout(clean: Scenario) -> None:
    """A query with no route to its peer ends at once with no reply (a link of the mesh still being made,
    as right after a resume): it failed, and the run was no longer its seed's (a CI run, once). The robot
    asks again until the query timeout would have run out, and judges the peer it met."""
    node, world = lone_robot(clean, world_timeout=60)
    keys, genes = wire.Keys("default"), GenomeLayout().size
    late_peer = MemoryTransport(world.bus)
    public = wire.encode_public(wire.PublicState("r01", -1, np.full(genes, 0.5), None, "r1.0"))
    acts = []

    async def go() -> None:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(SETTLE)
        world.subscribe(keys.act("r00"), lambda key, payload: acts.append(wire.decode_act(payload)))
        world.put(keys.sense("r00"), wire.encode_sense(wire.Sense("r00", 0, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0,
                                                                    False, 0, 0.0, ["r01"])))
        await asyncio.sleep(0.15)  # s: r01 becomes reachable well within the 0.5 s query timeout
        late_peer.queryable(keys.genome("r01"), lambda q: (q.reply(keys.genome("r01"), public), q.finish()))
        for _ in range(200):  # up to 1 s (the query timeout, with room) for the act
            if acts:
                break
            await asyncio.sleep(POLL)
        node.stop()
        await task

    asyncio.run(go())
    assert [a.tick for a in acts] == [0]
    assert node.counters["queries_retried"] >= 1 and node.counters["queries_failed"] == 0
    assert node.peers_answered == {"r01": 1}


def test_a_query_ends_with_its_answer_not_with_zenohs_end_of_it(clean: Scenario) -> None:
    """In a 100-robot mesh a query that also went out on a link being made or dropped has its answer at
    once, but Zenoh ends it only at its timeout (0.5 s on most ticks). The robot carries its frame on with
    the answer; the query's late end neither fails it nor carries the frame on again."""
    node, world = lone_robot(clean, world_timeout=60)
    keys, genes = wire.Keys("default"), GenomeLayout().size
    public = wire.encode_public(wire.PublicState("r01", -1, np.full(genes, 0.5), None, "r1.0"))
    bad = wire.encode_public(wire.PublicState("r01", 7, np.full(genes, 0.5), None, "r1.0"))  # another tick
    acts, late_ends = [], []

    def query(selector: str, timeout: float, on_reply: Callable[[Reply], None], on_done: Callable[[], None]) -> None:
        assert selector == keys.genome("r01") + "?tick=-1"
        on_reply(Reply(keys.genome("r01"), ok=bad))
        on_reply(Reply(keys.genome("r01"), ok=public))
        on_reply(Reply(keys.genome("r01"), ok=bad))  # after the answer: still counted
        end = threading.Timer(1.0, lambda: (late_ends.append(True), on_done()))  # s: twice the query timeout
        end.daemon = True
        end.start()

    node.t.query = query

    async def go() -> float:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(SETTLE)
        world.subscribe(keys.act("r00"), lambda key, payload: acts.append(wire.decode_act(payload)))
        started = time.monotonic()
        world.put(keys.sense("r00"), wire.encode_sense(wire.Sense("r00", 0, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0,
                                                                    False, 0, 0.0, ["r01"])))
        while not acts and time.monotonic() - started < 2.0:
            await asyncio.sleep(POLL)
        took = time.monotonic() - started
        while not late_ends:
            await asyncio.sleep(POLL)
        await asyncio.sleep(SETTLE)
        node.stop()
        await task
        return took

    took = asyncio.run(go())
    assert [a.tick for a in acts] == [0] and took < 0.5  # before the query's end (1 s), before its timeout
    assert node.counters["queries_failed"] == 0 and node.peers_answered == {"r01": 1}
    assert node.rejects["public"] == 2  # the state of another tick, before and after the answer
