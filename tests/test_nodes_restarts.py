"""Stops, restarts and resumes of the world and robot nodes over the in-memory transport: what a
node keeps on disk, what it resumes, and what it refuses to."""

import asyncio
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from memnodes import DEADLINE, POLL, SETTLE, START, run_on_bus, sense_frame, slow_lone_robot

from swarm import wire
from swarm.brain import Body, Brains
from swarm.engine import simulate
from swarm.genome import GenomeLayout, Genomes
from swarm.params import BrainParams
from swarm.robot_files import BRAIN_FILES
from swarm.robot_service import RobotConfig, RobotNode
from swarm.runconfig import RunSpec
from swarm.transport import MemoryBus, MemoryTransport
from swarm.world_service import WorldConfig, WorldNode
from worldsim.scenario import Scenario
from worldsim.world import World


def test_a_saved_brain_of_another_run_is_not_resumed(clean: Scenario, tmp_path: Path) -> None:
    """The systemd units always pass --resume: after run.json changes (another seed), the old state must not be
    picked up as if it were this run's."""
    body = Body.of(clean.with_overrides(robots=1))

    def node(run_id: str) -> RobotNode:
        return RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), body, 1),
                         RobotConfig(rid="r00", state_dir=tmp_path, resume=True, run_id=run_id))

    saved = node("run-a")
    saved.last_tick = 299
    saved.persist()
    other = node("run-b")
    other._resume()
    assert other.last_tick == -1 and other.resumes == 0  # started afresh
    same = node("run-a")
    same._resume()
    assert same.last_tick == 299 and same.resumes == 1


def test_a_world_checkpoint_of_another_run_is_not_resumed(clean: Scenario, tmp_path: Path) -> None:
    from swarm.persist import save_npz_atomic
    from swarm.world_files import CHECKPOINT

    scenario = clean.with_overrides(robots=2)
    save_npz_atomic(tmp_path / CHECKPOINT, {"node.meta": np.array('{"run": "run-a"}')})
    cfg = WorldConfig(steps=10, out=tmp_path, resume=True, run_id="run-b")
    world = WorldNode(MemoryTransport(MemoryBus()), World(scenario, 1), cfg, Genomes(GenomeLayout()))
    assert world._resume() == 0  # starts over: nothing of the other run's checkpoint is loaded
    spec = RunSpec(scenario, BrainParams(), 1, 100)
    assert spec.run_id != RunSpec(scenario, BrainParams(), 2, 100).run_id
    assert spec.run_id != RunSpec(scenario, BrainParams().with_overrides(max_age=300), 1, 100).run_id
    assert spec.run_id == RunSpec(scenario, BrainParams(), 1, 100).run_id


def test_a_resumed_world_waits_only_for_the_robots_present_at_its_checkpoint(clean: Scenario, tmp_path: Path) -> None:
    """A robot absent at the checkpoint is no part of the ticks the world replays: a restarted world that waited
    for every robot sat --start-timeout (120 s) when a host was lost for good (a user's audit)."""
    from swarm.persist import save_npz_atomic

    cfg = WorldConfig(steps=10, out=tmp_path, resume=True, run_id="run-b", start_timeout=60.0)
    world = WorldNode(MemoryTransport(MemoryBus()), World(clean.with_overrides(robots=3), 1), cfg,
                      Genomes(GenomeLayout()))
    assert world._robots_at_checkpoint() == {0, 1, 2}  # no checkpoint yet: every robot

    def checkpoint(run: str) -> None:
        save_npz_atomic(world.checkpoint_path, {"node.meta": np.array(f'{{"run": "{run}"}}'),
                                                "world.active": np.array([True, False, True]),
                                                "world.scalars": np.array([700, 0, 0, 3])})

    checkpoint("run-a")
    assert world._robots_at_checkpoint() == {0, 1, 2}  # another run's: the world starts over
    checkpoint("run-b")
    assert world._robots_at_checkpoint() == {0, 2}
    world._log_membership(0, True)  # a join while it waits is logged at the tick it resumes at, not 0
    assert json.loads((tmp_path / "membership.jsonl").read_text())["tick"] == 700
    world.present = {0, 2}
    asyncio.run(asyncio.wait_for(world._wait_for_robots(), 5))  # s: far less than its 60 s --start-timeout
    assert [bool(a) for a in world.world.active] == [True, False, True]


def test_a_world_resumed_after_its_run_finished_does_not_run_again(clean: Scenario, tmp_path: Path) -> None:
    """A unit restarted after the end (a reboot, --resume): the results stay as they were."""
    scenario = clean.with_overrides(robots=2)
    summary, world, _ = asyncio.run(run_on_bus(scenario, BrainParams(), 3, 60, tmp_path))
    assert summary["final_tick"] == 60
    before = (tmp_path / "world" / "summary.json").read_text()
    cfg = WorldConfig(steps=60, deadline=DEADLINE, start_timeout=START, out=tmp_path / "world", resume=True)
    again = WorldNode(MemoryTransport(MemoryBus()), World(scenario, 3), cfg, Genomes(GenomeLayout()))
    assert asyncio.run(again.run()) is None
    assert (tmp_path / "world" / "summary.json").read_text() == before
    robot = RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), Body.of(scenario), 3),
                      RobotConfig(rid="r00", state_dir=tmp_path / "r00", resume=True, steps=60))
    asyncio.run(asyncio.wait_for(robot.run(), 5))  # returns at once: its saved state is at the last tick
    assert robot.last_tick == 59


def test_a_robot_started_for_another_run_stops_when_it_meets_the_world(clean: Scenario, tmp_path: Path) -> None:
    """Parts of one swarm started with different seeds (or steps, scenario, brain): the robot asks the world's
    `run` and stops instead of acting in a world it was not made for."""
    scenario = clean.with_overrides(robots=1)
    bus = MemoryBus()
    cfg = WorldConfig(steps=50, deadline=DEADLINE, start_timeout=1, run_id="run-a", config={"seed": 1})
    world = WorldNode(MemoryTransport(bus), World(scenario, 1), cfg, Genomes(GenomeLayout()))
    robot = RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), Body.of(scenario), 2),
                      RobotConfig(rid="r00", world_timeout=5, run_id="run-b"))

    async def both() -> None:
        world_task = asyncio.create_task(world.run())
        await asyncio.sleep(SETTLE)
        await asyncio.wait_for(robot.run(), 10)
        world_task.cancel()
        await asyncio.gather(world_task, return_exceptions=True)

    asyncio.run(both())
    assert robot.other_run == "run-a"
    assert robot.counters["frames"] == 0  # frames wait for the check's answer, which stopped it


def test_a_robot_resumed_from_a_save_ahead_of_the_world_takes_the_worlds_ticks(clean: Scenario, tmp_path: Path) -> None:
    """The world checkpoints less often than robots save: after both restart (a reboot), the world replays
    ticks the robot already ran. The robot must act on them, not drop each one and cost it a deadline."""
    scenario = clean.with_overrides(robots=1)
    body = Body.of(scenario)
    saved = RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), body, 1),
                      RobotConfig(rid="r00", state_dir=tmp_path / "r00", run_id="run-a"))
    saved.last_tick = 299
    saved.persist()
    bus = MemoryBus()
    # a deadline of 0.3 s: 30 dropped frames would cost 9 s and 30 missing acts
    world = WorldNode(MemoryTransport(bus), World(scenario, 1),
                      WorldConfig(steps=30, deadline=0.3, start_timeout=START, run_id="run-a"), Genomes(GenomeLayout()))
    robot = RobotNode(MemoryTransport(bus), Brains([0], BrainParams(), body, 1),
                      RobotConfig(rid="r00", state_dir=tmp_path / "r00", resume=True, run_id="run-a",
                                  world_timeout=2))

    async def both() -> dict[str, Any]:
        robot_task = asyncio.create_task(robot.run())
        summary = await asyncio.wait_for(world.run(), 30)
        await asyncio.gather(robot_task, return_exceptions=True)
        return summary

    summary = asyncio.run(both())
    assert robot.resumes == 1 and summary["ticks_run"] == 30
    assert world.counters["acts_missing"] == 0 and robot.counters["late_frames"] == 0


def test_a_world_stopped_early_checkpoints_and_sums_up_only_the_ticks_it_ran(clean: Scenario, tmp_path: Path) -> None:
    """SIGTERM (a reboot, systemctl stop) before the last tick: --resume carries on from the tick it stopped
    at, and summary.json and trace.npy cover the ticks that ran, with no zeros after them."""
    from swarm.persist import load_npz
    from swarm.world_files import CHECKPOINT

    scenario = clean.with_overrides(robots=2)
    bus = MemoryBus()
    out = tmp_path / "world"
    world = WorldNode(MemoryTransport(bus), World(scenario, 5),
                      WorldConfig(steps=100_000, deadline=DEADLINE, start_timeout=START, out=out,
                                  config=RunSpec(scenario, BrainParams(), 5, 100_000).to_config("memory")),
                      Genomes(GenomeLayout()))
    robots = [RobotNode(MemoryTransport(bus), Brains([i], BrainParams(), Body.of(scenario), 5),
                        RobotConfig(rid=wire.robot_id(i, 2), world_timeout=2)) for i in range(2)]

    async def go() -> dict[str, Any]:
        tasks = [asyncio.create_task(r.run()) for r in robots]
        world_task = asyncio.create_task(world.run())
        while world.world.tick < 150:
            await asyncio.sleep(POLL)
        world.stop()
        summary = await asyncio.wait_for(world_task, 10)
        await asyncio.gather(*tasks, return_exceptions=True)
        return summary

    summary = asyncio.run(go())
    ran = summary["final_tick"]
    assert 150 <= ran < 100_000 and summary["steps_run"] == ran
    trace = np.load(out / "trace.npy")
    assert trace.size == ran and trace.min() > 0
    assert summary["steady_dirt_per_cell"] * scenario.width * scenario.height > 0
    # its revisit window (the last 20% of --steps) never opened: no figures, rather than "never cleaned"
    assert summary["revisit_interval"] is None and summary["never_cleaned_fraction"] is None
    assert int(load_npz(out / CHECKPOINT)["world.scalars"][0]) == ran


def test_a_robot_stops_after_the_frame_in_hand_even_with_frames_still_coming(clean: Scenario) -> None:
    """A stop (SIGTERM, the world's end) while a frame is in hand and the world keeps sending (real time,
    a SIGCONT backlog): the frames that come after it must not push the stop out of the bounded inbox."""
    import threading

    node, world, in_hand = slow_lone_robot(clean, 0.2)  # 0.2 s in hand: all 20 frames below arrive meanwhile
    keys = wire.Keys("default")

    async def go() -> None:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(2 * SETTLE)
        threading.Thread(target=world.put, args=(keys.sense("r00"), sense_frame(0))).start()
        # the frame in hand, waited for: a fixed SETTLE was no wait for a thread descheduled on a loaded machine,
        # whose frame then came after the stop and was rightly dropped (5 s: only a hang reaches it)
        await asyncio.get_running_loop().run_in_executor(None, in_hand.wait, 5)
        node.stop()
        for t in range(1, 21):
            world.put(keys.sense("r00"), sense_frame(t))
        await asyncio.wait_for(task, 5)  # before the fix it never returned

    asyncio.run(go())
    assert node.counters["frames"] == 1  # the frame in hand, and none of those that came after the stop


def test_a_swarm_stopped_and_resumed_whole_gives_the_uninterrupted_trace(clean: Scenario, tmp_path: Path) -> None:
    """SIGTERM to every part (a reboot), then all of them with --resume: the world checkpoints at its stop
    and the robots save on exit, so the run carries on bit for bit, recorded trace included."""
    scenario, params, steps = clean.with_overrides(robots=4), BrainParams(), 400
    spec = RunSpec(scenario, params, 3, steps)

    async def part(stop_at: int | None, resume: bool) -> tuple[dict[str, Any], WorldNode]:
        bus = MemoryBus()
        world = WorldNode(MemoryTransport(bus), World(scenario, 3),
                          WorldConfig(steps=steps, deadline=1.0, start_timeout=START, out=tmp_path / "world",
                                      config=spec.to_config("memory"), resume=resume, run_id=spec.run_id),
                          Genomes(GenomeLayout()))
        robots = [RobotNode(MemoryTransport(bus), Brains([i], params, Body.of(scenario), 3),
                            RobotConfig(rid=wire.robot_id(i, 4), state_dir=tmp_path / wire.robot_id(i, 4),
                                        resume=resume, run_id=spec.run_id, world_timeout=5, steps=steps))
                  for i in range(4)]
        tasks = [asyncio.create_task(r.run()) for r in robots]
        world_task = asyncio.create_task(world.run())
        if stop_at is not None:
            while world.world.tick < stop_at:
                await asyncio.sleep(POLL)
            world.stop()
            for r in robots:
                r.stop()
        summary = await world_task
        await asyncio.gather(*tasks, return_exceptions=True)
        return summary, world

    first, _ = asyncio.run(part(150, resume=False))
    assert 150 <= first["final_tick"] < steps
    second, world = asyncio.run(part(None, resume=True))
    assert world.resumes == 1 and second["final_tick"] == steps
    assert second["trace_sha256"] == simulate(scenario, params, 3, steps)["trace_sha256"]


def test_a_checkpoint_that_fails_half_way_leaves_the_world_as_it_was(clean: Scenario, tmp_path: Path) -> None:
    """A checkpoint whose world part loads but whose recorder part is missing: the world does not resume
    at the checkpoint's tick with an empty trace (the recorder and the world out of step), nor start over
    quietly beside robots that resume their brains: it says so and stays at tick 0."""

    from swarm.persist import StateError, save_npz_atomic
    from swarm.recorder import Recorder
    from swarm.world_files import CHECKPOINT

    scenario = clean.with_overrides(robots=2)
    ahead = World(scenario, 1)
    for _ in range(50):
        ahead.step(np.zeros(2), np.ones(2, dtype=np.int64))
    save_npz_atomic(tmp_path / CHECKPOINT, {**ahead.state(), "node.meta": np.array('{"run": "run-a"}')})
    cfg = WorldConfig(steps=100, out=tmp_path, resume=True, run_id="run-a")
    node = WorldNode(MemoryTransport(MemoryBus()), World(scenario, 1), cfg, Genomes(GenomeLayout()))
    node.recorder = Recorder(None, node.world, 100, 10, {}, Genomes(GenomeLayout()))
    with pytest.raises(StateError, match=rf"cannot resume: {tmp_path / CHECKPOINT} is damaged .*start the run over"):
        node._resume()
    assert node.world.tick == 0 and node.resumes == 0


def test_a_recorder_restore_that_fails_keeps_nothing_of_the_checkpoint(clean: Scenario) -> None:
    """A checkpoint whose recorder metadata is cut short: the fresh run must not carry its rows."""
    from swarm.recorder import Recorder

    world = World(clean.with_overrides(robots=2), 1)
    rec = Recorder(None, world, 100, 10, {}, Genomes(GenomeLayout()))
    bad = {"rec.trace": np.ones(30), "rec.meta": np.array('{"rows": [{"tick": 10}]}')}  # no "last"
    try:
        rec.restore(bad)
    except KeyError:
        pass
    assert rec.rows == [] and not rec.trace.any()


def test_frames_queued_before_a_stop_are_dropped_not_handled(clean: Scenario) -> None:
    """Stop after the frame in hand: the frames that queued behind it (a backlog after SIGCONT) are not
    stepped first, which would delay the stop by a tick each and act for ticks nobody will read."""
    import threading

    # 0.3 s in hand: the five frames below queue behind it, then the stop comes
    node, world, in_hand = slow_lone_robot(clean, 0.3)
    keys = wire.Keys("default")

    async def go() -> None:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(SETTLE)
        threading.Thread(target=world.put, args=(keys.sense("r00"), sense_frame(0))).start()
        await asyncio.get_running_loop().run_in_executor(None, in_hand.wait, 5)
        for t in range(1, 6):
            world.put(keys.sense("r00"), sense_frame(t))
        node.stop()
        await asyncio.wait_for(task, 5)

    asyncio.run(go())
    assert node.counters["frames"] == 1 and node.last_tick == 0


def test_a_damaged_saved_brain_is_moved_aside_and_the_robot_starts_afresh(clean: Scenario, tmp_path: Path) -> None:
    """Both saved files damaged is the disk's doing or a hand's: five identical restarts would not help,
    so the robot keeps working afresh and keeps the files; another robot's brain stays an error."""

    from swarm.persist import StateError

    body = Body.of(clean.with_overrides(robots=2))

    def node(rid: str, index: int) -> RobotNode:
        return RobotNode(MemoryTransport(MemoryBus()), Brains([index], BrainParams(), body, 1),
                         RobotConfig(rid=rid, state_dir=tmp_path, resume=True))

    for name in BRAIN_FILES:
        (tmp_path / name).write_bytes(b"ASICOST1 cut short")
    damaged = node("r00", 0)
    damaged._resume()
    assert damaged.last_tick == -1 and damaged.resumes == 0
    for name in BRAIN_FILES:
        assert not (tmp_path / name).exists() and (tmp_path / f"{name}.damaged").exists()
    saved = node("r01", 1)
    saved.persist()
    with pytest.raises(StateError, match="holds the state of r01"):
        node("r00", 0)._resume()


def test_a_saved_brain_that_does_not_fit_starts_the_robot_afresh_not_a_crash_loop(
        clean: Scenario, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A save of another version of the code (here one whose memory ring is a position shorter, as before commit
    5346d63): five restarts would fail alike, so the robot says so and starts afresh, as for a damaged save."""
    body = Body.of(clean.with_overrides(robots=1))

    def node(params: BrainParams) -> RobotNode:
        return RobotNode(MemoryTransport(MemoryBus()), Brains([0], params, body, 1),
                         RobotConfig(rid="r00", state_dir=tmp_path, resume=True))

    older = node(BrainParams(memory_max=31))
    older.last_tick = 299
    older.persist()
    current = node(BrainParams())
    genome = current.brains.genome.copy()
    current._resume()
    assert current.last_tick == -1 and current.resumes == 0
    assert np.array_equal(current.brains.genome, genome)  # nothing of the save was loaded
    assert "does not fit this robot's" in capsys.readouterr().err


def test_a_robot_whose_last_save_was_cut_short_resumes_from_the_save_before(clean: Scenario, tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Power lost mid-save tears one of the two files: the robot carries on from the other, one save older."""
    body = Body.of(clean.with_overrides(robots=1))

    def node() -> RobotNode:
        return RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), body, 1),
                         RobotConfig(rid="r0", state_dir=tmp_path, resume=True))

    saver = node()
    for tick in (49, 99):
        saver.last_tick = tick
        saver.persist()
    saver.slots.close()
    torn = tmp_path / BRAIN_FILES[1]  # the second save's file
    torn.write_bytes(torn.read_bytes()[:100])
    resumed = node()
    resumed._resume()
    assert resumed.last_tick == 49 and resumed.resumes == 1
    assert "resuming from the other save" in capsys.readouterr().err


def test_a_world_seen_after_the_robot_stopped_asks_nothing_of_a_closed_session(clean: Scenario) -> None:
    """The liveliness callback is handed to the loop, which may run it at its close, after the session's
    close: asking the world's run then raised "session closed" into asyncio's log (a 100-robot mesh)."""
    body = Body.of(clean.with_overrides(robots=1))

    class Closed(MemoryTransport):
        def query(self, *args: Any, **kwargs: Any) -> None:
            raise RuntimeError("session closed")

    node = RobotNode(Closed(MemoryBus()), Brains([0], BrainParams(), body, 1),
                     RobotConfig(rid="r0", run_id="0123456789abcdef"))
    node.stop()
    node._world_seen(True)  # raised before
    assert not node.world_alive


def test_another_runs_end_mark_is_removed_when_a_world_resumes_a_new_run(clean: Scenario, tmp_path: Path) -> None:
    """A deployed world given a new run config (its unit always resumes): the old run's world_done.json
    would make `swarm watch` call the new run finished at once."""
    import json

    from swarm.world_files import DONE

    (tmp_path / DONE).write_text(json.dumps({"run": "run-a", "final_tick": 100}))
    cfg = WorldConfig(steps=100, out=tmp_path, resume=True, run_id="run-b")
    node = WorldNode(MemoryTransport(MemoryBus()), World(clean.with_overrides(robots=2), 1), cfg,
                     Genomes(GenomeLayout()))
    assert not node._done_already() and not (tmp_path / DONE).exists()
    (tmp_path / DONE).write_text(json.dumps({"run": "run-b", "final_tick": 100}))
    assert node._done_already() and (tmp_path / DONE).exists()  # its own end stays
