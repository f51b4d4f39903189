"""`swarm chaos`'s checks fail on the faults they are there to catch (an audit made each fault happen in a real
run; here each is written as the files such a run leaves, without a swarm)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from swarm.chaos import ChaosRun

ROBOTS = ["r00", "r01", "r02"]


def _write_run(out: Path, members: list[dict[str, Any]], summary: dict[str, Any] | None = None,
               lineage: list[tuple[int, int, int, str, str]] | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps({"final_tick": 900, "ticks_run": 900, "tick_wait_max_ms": 40.0,
                                                  "tick_wait_p50_ms": 4.0, "mode": "lockstep", "restarts": 0,
                                                  "dead": [], **(summary or {})}))
    (out / "membership.jsonl").write_text("".join(json.dumps(m) + "\n" for m in members))
    rows = "".join(f"{t},{r},{g},{a},{b}\n" for t, r, g, a, b in lineage or [])
    (out / "lineage.csv").write_text("tick,robot,generation,parent_a,parent_b\n" + rows)


def _joins(robots: list[str], t: float = 100.0) -> list[dict[str, Any]]:
    return [{"t": t, "tick": 0, "robot": r, "joined": True} for r in robots]


def _log(*events: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"event": "started", "t": 99.0}, *events, {"event": "stopping", "t": 200.0}]


def test_a_robot_the_world_never_saw_is_missing_at_the_end(tmp_path: Path) -> None:
    """r02 never joined (it never started, or was marked dead before it linked): the check read only the robots
    in membership.jsonl, so a swarm short of a robot from the start passed every_robot_there_at_the_end."""
    _write_run(tmp_path, _joins(["r00", "r01"]))
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log()
    report = run.check(dict.fromkeys(["r00", "r01", "world"], 0.1), 130)
    assert report["missing_at_end"] == ["r02"]
    assert report["ok"]["every_robot_there_at_the_end"] is False


def _kill_world(t: float, checkpoint_tick: int | None) -> dict[str, Any]:
    return {"event": "kill-world", "target": "world", "t": t,
            "saved": None if checkpoint_tick is None else {"checkpoint_tick": checkpoint_tick}}


def test_a_killed_world_that_started_over_fails_world_resumed(tmp_path: Path) -> None:
    """A real run whose world_checkpoint.npz was deleted between the world's SIGKILL and its restart: the world
    started over at tick 0 (its robots back at their start with it), every earlier tick lost, and every check
    passed. The world must come back from the checkpoint it had when it was killed."""
    _write_run(tmp_path, _joins(ROBOTS), {"final_tick": 4800, "ticks_run": 4800, "world_resumes": 0})
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log(_kill_world(150.0, 2600))
    report = run.check(dict.fromkeys([*ROBOTS, "world"], 0.1), 130)
    assert report["ok"]["world_resumed"] is False


def test_a_killed_world_back_at_its_checkpoint_passes_world_resumed(tmp_path: Path) -> None:
    _write_run(tmp_path, _joins(ROBOTS), {"final_tick": 4800, "ticks_run": 2200, "world_resumes": 1})
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log(_kill_world(150.0, 2600))
    assert run.check(dict.fromkeys([*ROBOTS, "world"], 0.1), 130)["ok"]["world_resumed"] is True


def test_world_resumed_is_skipped_without_a_world_kill_or_before_the_first_checkpoint(tmp_path: Path) -> None:
    _write_run(tmp_path, _joins(ROBOTS))
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log()
    assert run.check({}, 130)["skipped"]["world_resumed"] == "the world was not killed"
    run.log = _log(_kill_world(101.0, None))  # it starts over at tick 0, as it must, and its robots with it
    assert run.check({}, 130)["skipped"]["world_resumed"] == "the world was killed before its first checkpoint"


def test_the_world_kill_records_the_checkpoint_it_must_resume_from(tmp_path: Path) -> None:
    from swarm.chaos import world_checkpoint_tick

    assert world_checkpoint_tick(tmp_path) is None
    np.savez(tmp_path / "world_checkpoint.npz", **{"world.scalars": np.array([2600, 7])})
    assert world_checkpoint_tick(tmp_path) == 2600
