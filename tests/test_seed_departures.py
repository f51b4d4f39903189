"""The note at the end of `swarm run` when a lockstep run may not give its seed's trace (swarm.run_end), and the
unanswered peers it names (a robot's peers_unanswered)."""

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm.brain import Body, Brains
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.run_end import LARGE_MESH, departures_note, pace_note, realtime_note, seed_departures
from swarm.transport import MemoryBus, MemoryTransport
from worldsim.scenario import load_scenario

CLEAN_COUNTERS = {"acts_missing": 0, "robots_left": 0, "acts_lost_robot_left": 0, "acts_late": 0}


def summary(**changes: Any) -> dict[str, Any]:
    """A finished 3-robot lockstep run's summary, as swarm.merge writes it, with `changes` on top."""
    s: dict[str, Any] = {"mode": "lockstep", "genome_queries_failed": 0, "world_counters": dict(CLEAN_COUNTERS),
                         "supervision": {rid: {"restarts": 0, "dead": False} for rid in ("world", "r0", "r1", "r2")}}
    for key, value in changes.items():
        if key in CLEAN_COUNTERS:
            s["world_counters"][key] = value
        else:
            s[key] = value
    return s


def test_a_run_with_nothing_left_out_has_no_note() -> None:
    assert seed_departures(summary()) == []
    assert departures_note(summary(), mesh_robots=100) is None
    # a late act is taken before the deadline, and the world's own restarts keep the trace
    world_restarted = summary(acts_late=4)
    world_restarted["supervision"]["world"]["restarts"] = 2
    assert departures_note(world_restarted, mesh_robots=3) is None


def test_each_departure_is_named_with_its_count() -> None:
    s = summary(genome_queries_failed=14, acts_missing=5, robots_left=1, acts_lost_robot_left=2)
    s["supervision"]["r1"]["restarts"] = 3
    assert seed_departures(s) == ["genome queries with no answer: 14", "acts missed at the deadline: 5",
                                  "robots that left before the end: 1", "acts lost with a robot that left: 2",
                                  "robot restarts from a save: 3"]
    for only in ({"genome_queries_failed": 1}, {"acts_missing": 1}, {"robots_left": 1}, {"acts_lost_robot_left": 1}):
        assert len(seed_departures(summary(**only))) == 1, only


def test_two_processes_as_one_robot_are_a_departure() -> None:
    """A second `swarm robot --id r00` started mid-run (a user's audit: 4 robots, seed 1, 20000 ticks) had the
    world take whichever r00's act came first, 17,337 ticks of them twice, and end with another trace than
    `swarm sim`'s; the world's log said so once at tick 1619, and `swarm run --only world` ended with no note."""
    s = summary()
    s["world_counters"]["acts_duplicate"] = 17337
    assert seed_departures(s) == ["acts of one robot for one tick that came twice (two processes as one robot?): "
                                  "17337"]


def test_a_real_time_run_has_no_note() -> None:
    """It is never its seed's: its acts are taken as they come, so the note would say nothing."""
    assert departures_note(summary(mode="realtime", acts_missing=50, genome_queries_failed=3), 100) is None


def test_a_large_mesh_with_failed_queries_is_pointed_to_the_router() -> None:
    s = summary(genome_queries_failed=69)
    note = departures_note(s, mesh_robots=LARGE_MESH)
    assert note is not None and note.startswith("note: this run may not give its seed's trace")
    assert "genome queries with no answer: 69" in note and "--router" in note and "docs/deploy.md" in note
    small = departures_note(s, mesh_robots=LARGE_MESH - 1)  # and a router's swarm is given as 0
    assert small is not None and "--router" not in small
    # acts missed alone are not what a router cures
    assert "--router" not in (departures_note(summary(acts_missing=3), mesh_robots=100) or "")


def test_the_pairs_that_lost_most_queries_are_named() -> None:
    s = summary(genome_queries_failed=30, acts_missing=2,
                genome_peers_unanswered={"r83": {"r86": 12, "r09": 1}, "r86": {"r83": 11}, "r01": {"r02": 2},
                                         "r02": {"r01": 2}})
    first, second = seed_departures(s)
    assert first == "genome queries with no answer: 30 (most: r83 asking r86 12, r86 asking r83 11, r01 asking r02 2)"
    assert second == "acts missed at the deadline: 2"


def test_a_robots_unanswered_peers_survive_its_restart_and_reach_its_robot_json(tmp_path: Path) -> None:
    """A robot restarted mid-run carries its counts on, as it does peers_answered; a save of an earlier
    version, which has none, resumes with none."""
    clean = load_scenario("clean")
    body = Body.of(clean.with_overrides(robots=1))

    def node() -> RobotNode:
        return RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), body, 1),
                         RobotConfig(rid="r00", state_dir=tmp_path, resume=True, run_id="run-a"))

    saved = node()
    saved.last_tick, saved.peers_unanswered = 99, {"r03": 4}
    saved.persist()
    resumed = node()
    resumed._resume()
    assert resumed.resumes == 1 and resumed.peers_unanswered == {"r03": 4}
    resumed.controls = resumed.frames  # run() makes the control inbox; robot.json reads only its `dropped`
    resumed.save_summary()
    assert json.loads((tmp_path / "robot.json").read_text())["peers_unanswered"] == {"r03": 4}

    older = node()
    older.last_tick = 99
    older.persist()
    state = older.slots.load()
    record = json.loads(str(state["node"]))
    del record["peers_unanswered"]  # as an earlier version saved it
    older.slots.save({**state, "node": np.array(json.dumps(record))})
    again = node()
    again._resume()
    assert again.resumes == 1 and again.peers_unanswered == {}


def test_a_world_alone_ends_with_the_note_swarm_run_ends_with(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A `swarm world` restarted with another seed while robots of the old run were there (a user's audit) started
    its tick 0 with them: they left at once (status 4, another run), and the run was not its seed's. `swarm run`
    ends such a run with a note; the world alone, run by hand on its host, printed its summary line and nothing."""
    from swarm import processes
    from swarm.cli_parser import build_parser

    async def served(factory: object, args: object, stops_with_world: bool = False) -> dict[str, object]:
        return {"mode": "lockstep", "ticks_run": 20, "world_counters": {"robots_left": 3, "acts_lost_robot_left": 3}}

    monkeypatch.setattr(processes, "_serve", served)
    args = build_parser().parse_args(["world", "--robots", "3", "--steps", "20", "--out", str(tmp_path / "w")])
    assert processes.world_main(args) == 0
    assert "note: this run may not give its seed's trace" in capsys.readouterr().err


def realtime(**counters: Any) -> dict[str, Any]:
    """A finished 20-robot real-time run's summary at 40 Hz, its world counters `counters`."""
    return {"mode": "realtime", "tick_hz": 40.0, "steps_per_second": 39.7, "lateness_p50_ms": 1.09,
            "lateness_p99_ms": 9.15, "world_counters": {"frames_sent": 24000, "acts_late": 0, **counters}}


def test_a_real_time_run_that_missed_acts_or_fell_behind_says_so() -> None:
    """It said steps_per_second=40 and nothing more, with 2.25% of its acts missed (or 99.5% at --tick-hz 1e9).
    Above 0.1% missed it says what keeps up."""
    note = realtime_note(realtime(acts_missing=540, acts_late=540, clock_slips=6, clock_slipped_ms=410))
    assert note == ("note: real time at --tick-hz 40.0: 540 of 24,000 actions (2.25%) missed their tick (540 came "
                    "late); the world fell behind its clock 6 times and started it over (0.41 s in all); tick lateness "
                    "p50 1.1 ms, p99 9.2 ms; 39.70 ticks/s (summary.json counts them); a lower --tick-hz, fewer robots "
                    "or a less loaded machine keep up")
    few = realtime_note(realtime(acts_missing=18, acts_late=18))  # 0.075%: said, with no advice
    assert few is not None and "18 of 24,000 actions (0.07%)" in few and "keep up" not in few
    slipped = realtime_note(realtime(clock_slips=1, clock_slipped_ms=91))  # once, no act missed: no advice either
    assert slipped is not None and "behind its clock 1 time and" in slipped and "keep up" not in slipped
    assert realtime_note(realtime(acts_missing=0, clock_slips=0)) is None
    assert realtime_note(summary(acts_missing=5)) is None  # lockstep: departures_note says it


def test_a_real_time_world_alone_ends_with_the_same_note(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    from swarm import processes
    from swarm.cli_parser import build_parser

    async def served(factory: object, args: object, stops_with_world: bool = False) -> dict[str, object]:
        return realtime(acts_missing=540)

    monkeypatch.setattr(processes, "_serve", served)
    args = build_parser().parse_args(["world", "--robots", "3", "--steps", "20", "--tick-hz", "40", "--out",
                                      str(tmp_path / "w")])
    assert processes.world_main(args) == 0
    assert "note: real time at --tick-hz 40.0: 540 of 24,000 actions (2.25%)" in capsys.readouterr().err


def test_a_resume_at_another_pace_than_the_runs_is_said(tmp_path: Path) -> None:
    """A real-time run resumed without --tick-hz carried on in lockstep with nothing said, its config.json rewritten
    as lockstep's and its summary.json a lockstep run's, its acts_missing counted in real time until then."""
    (tmp_path / "config.json").write_text(json.dumps({"mode": "realtime", "tick_hz": 20.0}))
    assert pace_note(tmp_path, None) == ("note: --resume: this run ran in real time at --tick-hz 20 (its config.json) "
                                         "and carries on in lockstep; give --tick-hz 20 to keep its pace")
    assert pace_note(tmp_path, 40.0) == ("note: --resume: this run ran in real time at --tick-hz 20 (its config.json) "
                                         "and carries on at --tick-hz 40; give --tick-hz 20 to keep its pace")
    assert pace_note(tmp_path, 20.0) is None
    (tmp_path / "config.json").write_text(json.dumps({"mode": "lockstep", "tick_hz": None}))
    assert pace_note(tmp_path, None) is None
    assert pace_note(tmp_path, 5.0) == ("note: --resume: this run ran in lockstep (its config.json) and carries on at "
                                        "--tick-hz 5; leave out --tick-hz to keep its pace")
    (tmp_path / "config.json").write_text("{")  # torn, or none: nothing to compare with
    assert pace_note(tmp_path, 5.0) is None and pace_note(tmp_path / "none", 5.0) is None


def test_a_resume_of_a_folder_of_another_run_is_refused_with_no_note_on_its_pace(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Seen in an audit: `swarm run --resume --seed 2` into a real-time run of seed 1 said first that "this run ran
    in real time ... and carries on in lockstep", then refused the folder as another run's."""
    from swarm.cli import main
    from swarm.runconfig import TRACE_VERSION

    held = "0123456789abcdef"  # seed 1's, say
    (tmp_path / "run_config.json").write_text(json.dumps({"run_id": held, "trace_version": TRACE_VERSION}))
    (tmp_path / "config.json").write_text(json.dumps({"run_id": held, "mode": "realtime", "tick_hz": 20.0}))
    status = main(["run", "--resume", "--robots", "3", "--steps", "20", "--seed", "2", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert err[0].startswith(f"swarm: error: --resume: {tmp_path} holds another run (run id {held}")
    assert pace_note(tmp_path, None, held) and pace_note(tmp_path, None, "another") is None


def test_a_resume_refused_for_another_run_names_the_flags_that_differ(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """It named two run ids only; the robot's refusal for the same mistake names the flag to mend."""
    from swarm.cli import main
    from swarm.runconfig import RunSpec

    started = RunSpec(load_scenario("clean").with_overrides(robots=3), BrainParams(), 1, 20)
    (tmp_path / "run_config.json").write_text(json.dumps(started.to_config("distributed", swarm="default")))
    status = main(["run", "--resume", "--robots", "3", "--steps", "20", "--seed", "2", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and f"run id {started.run_id}" in err[0], err
    assert "; seed: 2 here, 1 there" in err[0]  # (and the brain built here, with affinity on: the scenario has it off)
