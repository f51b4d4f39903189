"""A robot's state folder reused by another run (another seed, say: a unit's run.json changed, a folder given to
`swarm robot --state-dir` twice): the robot starts afresh, and nothing of the other run stays in the folder to be
merged into this one's results."""

from __future__ import annotations

import json
from pathlib import Path

from swarm.births_log import BIRTHS_LOG
from swarm.brain import Body, Brains
from swarm.merge import read_robot, run_of
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.transport import MemoryBus, MemoryTransport
from worldsim.scenario import load_scenario


def node(folder: Path, run_id: str, seed: int, resume: bool) -> RobotNode:
    body = Body.of(load_scenario("clean").with_overrides(robots=1))
    n = RobotNode(MemoryTransport(MemoryBus()), Brains([0], BrainParams(), body, seed),
                  RobotConfig(rid="r00", state_dir=folder, resume=resume, run_id=run_id))
    n.controls = n.frames  # run() makes the control inbox; robot.json reads only its `dropped`
    return n


def live(n: RobotNode, ticks: range) -> None:
    """Status rows at each of `ticks`, and a save at the last, as a robot's log interval and persist make them."""
    for tick in ticks:
        n.last_tick = tick - 1
        n._append_status(n.status(final=tick == ticks[-1]))
    n.persist()


def test_a_robot_started_afresh_over_another_runs_folder_leaves_none_of_its_rows(tmp_path: Path) -> None:
    """Run a (seed 1) lived to tick 800; run b's r00 (seed 2), given the same folder with --resume, says the
    folder is another run's and starts afresh, and is killed at tick 300 (no robot.json). The merge reads the
    folder's rows by tick: run a's rows of ticks 400 to 800 were taken as run b's, and run a's robot.json made
    the folder one of another run, left out of run b's merge."""
    folder = tmp_path / "r00"
    a = node(folder, "run-a", seed=1, resume=False)
    live(a, range(0, 801, 100))
    a.save_summary()
    (folder / BIRTHS_LOG).write_text("a line of run a's lineage\n")

    b = node(folder, "run-b", seed=2, resume=True)
    b.leave_other_runs_folder()  # as run() does first
    b._resume()
    assert b.last_tick == -1 and b.resumes == 0  # afresh
    live(b, range(0, 301, 100))  # then SIGKILLed: no robot.json of its own
    assert sorted(read_robot(folder).rows) == [0, 100, 200, 300]
    assert run_of(folder, {}) == "run-b" and not (folder / "robot.json").exists()
    assert "run a" not in (folder / BIRTHS_LOG).read_text(errors="replace")
    # run a's files are aside, not deleted: run b's robot may be the mistaken one (a mistyped flag), which its
    # world then refuses, and run a must survive that
    aside = folder / "other-run-run-a"
    assert (aside / BIRTHS_LOG).read_text() == "a line of run a's lineage\n"
    assert len((aside / "status.jsonl").read_text().splitlines()) == 9  # its rows of ticks 0 to 800
    assert json.loads((aside / "robot.json").read_text())["run"] == "run-a" and (aside / "brain-a.state").exists()


def test_a_robot_without_resume_also_clears_another_runs_folder(tmp_path: Path) -> None:
    folder = tmp_path / "r00"
    live(node(folder, "run-a", seed=1, resume=False), range(0, 801, 100))
    b = node(folder, "run-b", seed=2, resume=False)
    b.leave_other_runs_folder()
    live(b, range(0, 101, 100))
    assert sorted(read_robot(folder).rows) == [0, 100] and run_of(folder, {}) == "run-b"


def test_a_robot_of_the_folders_own_run_keeps_its_rows(tmp_path: Path) -> None:
    """The same run resumed: its rows before the restart are this robot's history, and stay."""
    folder = tmp_path / "r00"
    live(node(folder, "run-a", seed=1, resume=False), range(0, 301, 100))
    again = node(folder, "run-a", seed=1, resume=True)
    again.leave_other_runs_folder()
    again._resume()
    assert again.last_tick == 299 and again.resumes == 1
    assert sorted(read_robot(folder).rows) == [0, 100, 200, 300]
