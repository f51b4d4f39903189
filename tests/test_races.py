"""Interleavings of a robot's and a world's threads, each forced with events over the in-memory transport: the
loop's news of the world against a frame being taken, a run check's stop against a frame on its way in, and
the world's membership check against a robot's leave still on its way to the loop."""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import AsyncIterator, Callable
from types import SimpleNamespace

import pytest
from memnodes import sense_frame
from test_node_rules import world_node

from swarm import transport, wire, world_membership
from swarm.brain import Body, Brains
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.transport import Feed, MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World

KEYS = wire.Keys("default")
WAIT = 5.0  # s at most for a thread to get where the test waits for it: only a hang hits it
BLOCKED = 0.2  # s the loop's thread is given to finish where a lock may rightly hold it
# s for a cancelled check to end: it ends on the loop's next turn, well under 1 ms; only a lost cancel reaches
# this. At 1 s a test process descheduled for a second at the check's start (a loaded machine) could too
ENDS = 5.0


def robot(clean: Scenario, cls: type[RobotNode] = RobotNode, run_id: str = "") -> RobotNode:
    return cls(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1),
               RobotConfig(rid="r00", world_timeout=60, run_id=run_id))


class PausedAdmit(RobotNode):
    """A robot whose frame thread, in `_admit`, stops right after reading `_world_back` until `go` is set."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        self.pausing = False
        self.read, self.go = threading.Event(), threading.Event()
        super().__init__(*args, **kwargs)

    @property
    def _world_back(self) -> bool:
        value = self.__dict__["_world_back_value"]
        if self.pausing and threading.current_thread() is not threading.main_thread():
            self.pausing = False
            self.read.set()
            self.go.wait(WAIT)
        return value

    @_world_back.setter
    def _world_back(self, value: bool) -> None:
        self.__dict__["_world_back_value"] = value


def test_the_news_of_the_worlds_end_during_a_frames_admission_still_lets_the_replay_in(clean: Scenario) -> None:
    """The dead world's last frame is admitted on the frame thread while the loop hears of the world's end: the
    loop's `_accept_any_tick = True` must not be overwritten by the frame's use of the pass it read before.
    Lost, the restarted world's replay (ticks already run) is dropped as late, and the robot never returns
    to its checkpoint: the world waits a deadline for it on every replayed tick and the run forks."""
    node = robot(clean, PausedAdmit)
    node.last_tick, node._accept_any_tick = 229, False  # well into the run, the world there
    node.pausing = True
    admitted: list[wire.Sense | None] = []
    frame_thread = threading.Thread(target=lambda: admitted.append(node._admit(wire.decode_sense(sense_frame(230)))))
    frame_thread.start()
    assert node.read.wait(WAIT)  # the frame thread read _world_back (True): the world was there
    loop_thread = threading.Thread(target=node._world_seen, args=(False,))  # the world's token went
    loop_thread.start()
    loop_thread.join(BLOCKED)
    node.go.set()
    frame_thread.join(WAIT)
    loop_thread.join(WAIT)
    assert admitted[0] is not None
    node.last_tick = 230
    node._world_seen(True)  # the restarted world's token
    replay = node._admit(wire.decode_sense(sense_frame(200)))  # its first frame: a tick this robot ran
    assert replay is not None and node.counters["late_frames"] == 0


def test_a_frame_on_its_way_in_as_the_run_check_stops_the_robot_is_not_acted_on(clean: Scenario) -> None:
    """A frame of a world of another run, come in while the run check held the gate: the check's end says
    another run and stops the robot, and the stop opens the gate (for a frame thread waiting there). A
    receive thread that passed `_on_sense`'s stopping check before the stop and looks at the gate after
    it must not take the frame: no frame that came before the check's answer is acted on."""
    node = robot(clean, run_id="run-b")
    acts: list[bytes] = []
    node._put_act = acts.append
    check = node.run_gate.hold()  # the world's token came: the check holds the gate
    decoding, go = threading.Event(), threading.Event()
    real_decode, real_stop = node._decode, node.run_gate.stop

    def slow_decode(raw: bytes) -> wire.Sense | None:
        decoding.set()
        go.wait(WAIT)
        return real_decode(raw)

    node._decode = slow_decode
    receive = threading.Thread(target=node._on_sense, args=(KEYS.sense("r00"), sense_frame(0)))

    def stop_then_frame() -> None:  # stop() opens the gate, then pushes its marker: the frame goes in between
        real_stop()
        go.set()
        receive.join(WAIT)

    node.run_gate.stop = stop_then_frame
    receive.start()
    assert decoding.wait(WAIT)  # past the stopping check, before the stop
    node._run_check_done(check, {"ours": None, "other": "run-a"})  # on a receive thread: another run; stopping
    receive.join(WAIT)
    assert node.other_run == "run-a" and node.stopping.is_set()
    assert acts == [] and node.counters["frames"] == 0


def test_a_robot_whose_leave_is_still_on_its_way_to_the_loop_is_not_taken_back(clean: Scenario,
                                                                               monkeypatch: pytest.MonkeyPatch
                                                                               ) -> None:
    """r00 is alive but not present (the liveliness stream lost its put: what the membership check is for); the
    check's liveliness query answers with its token; r00 dies as the answer is read: its leave, pushed into
    the world's Feed on a receive thread, is not yet drained when the check looks. Taking r00 back behind its
    own leave leaves a ghost present for good (nothing takes a robot out but a leave), and the world waits
    a deadline for it on every tick."""
    monkeypatch.setattr(world_membership, "RECONCILE_SECONDS", 0.01)
    bus = MemoryBus()
    scenario = clean.with_overrides(robots=2)
    world = WorldNode(MemoryTransport(bus), World(scenario, 1), WorldConfig(steps=100), Genomes(GenomeLayout()))
    key = KEYS.alive_robot(wire.robot_id(0, 2))
    token = MemoryTransport(bus).token(key)  # r00's: no liveliness subscription here, so never `present`
    armed = [True]

    async def go() -> None:
        loop = asyncio.get_running_loop()
        world._loop, world._all_in = loop, asyncio.Event()  # as run() sets them
        feed = Feed(loop, world._on_items)
        real_timeout = asyncio.timeout

        @contextlib.asynccontextmanager
        async def timeout(delay: float) -> AsyncIterator[None]:
            async with real_timeout(delay):
                yield
            if armed:  # the query's answer (with r00's token) is in: r00 dies, its leave comes on a receive thread
                armed.clear()

                def dies() -> None:
                    token.close()
                    feed.push_threadsafe((key, False))

                receive = threading.Thread(target=dies)
                receive.start()
                receive.join()

        # the check's wait for its answer (swarm.transport.gather_answers)
        monkeypatch.setattr(transport, "asyncio", SimpleNamespace(**{**vars(asyncio), "timeout": timeout}))
        task = asyncio.create_task(world._reconcile_membership(feed))
        while armed:
            await asyncio.sleep(0.005)
        await asyncio.sleep(0.2)  # many more checks: the token is gone, none may take r00 back
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    asyncio.run(go())
    assert world._leaves == {0: 1}
    assert world.present == set() and world.counters["robots_reconciled"] == 0


@pytest.mark.parametrize("turns", range(6))
def test_the_membership_check_ends_when_cancelled_as_its_answer_comes(clean: Scenario, turns: int,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """The world cancels its membership check at its end. A cancel that came `turns` turns of the loop after the
    check's answer was handed to the loop was dropped by Python 3.11's `asyncio.wait_for` when what it awaited was
    done by then: the check lived on, and the world's exit waited for it for ever."""
    monkeypatch.setattr(world_membership, "RECONCILE_SECONDS", 0.01)
    world = world_node(clean, robots=1)

    async def go() -> bool:
        loop = asyncio.get_running_loop()
        feed = Feed(loop, world._on_items)
        task: asyncio.Task[None] | None = None
        real_alive_now = world.t.alive_now

        def later(turns_left: int) -> None:
            if turns_left:
                loop.call_soon(later, turns_left - 1)
            else:
                assert task is not None
                task.cancel()

        def alive_now(key_expr: str, timeout: float, on_key: Callable[[str], None],
                      on_done: Callable[[], None]) -> None:
            def done_then_cancel() -> None:
                on_done()
                loop.call_soon_threadsafe(later, turns)

            real_alive_now(key_expr, timeout, on_key, done_then_cancel)

        world.t.alive_now = alive_now
        task = asyncio.create_task(world._reconcile_membership(feed))
        finished, _ = await asyncio.wait([task], timeout=ENDS)
        if not finished:
            world.t.alive_now = real_alive_now
            task.cancel()  # once more, so that the test ends
        return bool(finished) and task.cancelled()

    assert asyncio.run(go())


def test_frames_that_come_after_a_frame_failed_never_push_its_marker_out_of_the_inbox(clean: Scenario) -> None:
    """A frame handler that failed leaves a marker in the bounded inbox, which drops its oldest item when full:
    the frames the world sent on (one a deadline) were still queued behind it, and 16 of them dropped the
    marker, so the failure came out only at the robot's next stop while it went on acting."""
    node = robot(clean)
    assert node._turn.acquire(blocking=False)  # the frame in hand
    node._fail(RuntimeError("the disk is full"))
    for tick in range(1, 3 * node.frames.maxsize):
        node._on_sense(KEYS.sense("r00"), sense_frame(tick))
    assert list(node.frames.items) == [None] and node.frames.dropped == 0
