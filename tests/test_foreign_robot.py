"""A robot of another codebase joins a swarm: examples/foreign_robot.py, written from docs/protocol.md
alone (standard library, zenoh, msgpack and numpy; nothing of this package), runs as one robot of a real
swarm beside robots of this package, and neither side stalls, rejects or misses the other."""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from procs import free_port, read_json, running, ticks_done, wait_for

from swarm.run_end import present_at_end, wait_for_robot_reports

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "foreign_robot.py"
ALLOWED = {"__future__", "argparse", "collections", "hashlib", "json", "math", "queue", "random", "re", "sys",
           "threading", "time", "typing", "msgpack", "numpy", "zenoh"}  # the standard library's, and three others
RUN = 180  # s for 600 lockstep ticks of 6 robot processes: about 15 s here, far more on a loaded 2-core machine
STEPS, SEED, ROBOTS = 600, 7, 6  # seed 7: the foreign robot r05 meets natives a few times in 600 ticks


@pytest.mark.parametrize("example", ["foreign_robot.py", "foreign_world.py"])
def test_the_example_imports_nothing_of_this_package(example: str) -> None:
    tree = ast.parse((EXAMPLE.parent / example).read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported <= ALLOWED, imported - ALLOWED


def swarm_with_foreign_r05(tmp_path: Path, steps: int, seed: int, kill_world_at: int | None = None
                           ) -> tuple[Path, dict[str, Any]]:
    """A world part, a robots part of r00-r04 and the example as r05, over real processes: the run folder
    and r05's counters. With `kill_world_at`, the world is SIGKILLed between two checkpoints past that tick
    (its part's supervisor restarts it from its last one)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    out, endpoint = tmp_path / "run", f"tcp/127.0.0.1:{free_port()}"
    common = ["--robots", str(ROBOTS), "--steps", str(steps), "--seed", str(seed), "--swarm", "foreign",
              "--out", str(out), "--quiet"]
    with running("run", "--only", "world", *common, "-l", endpoint, log=tmp_path / "world.log") as world, \
            running("run", "--only", "robots", "--ids", "r00-r04", *common, "-e", endpoint,
                    log=tmp_path / "robots.log") as natives, \
            open(tmp_path / "r05.log", "w") as log:
        foreign = subprocess.Popen([sys.executable, str(EXAMPLE), "--swarm", "foreign", "--id", "r05", "--seed",
                                    str(seed), "-e", endpoint], stdout=subprocess.PIPE, stderr=log, text=True,
                                   cwd=tmp_path)
        if kill_world_at is not None:
            pids = wait_for(lambda: read_json(out / "processes-world.json"), RUN, "the world part's processes")["pids"]
            wait_for(lambda: (out / "world_checkpoint.npz").exists() and ticks_done(out) >= kill_world_at, RUN,
                     f"{kill_world_at} ticks and a world checkpoint")
            time.sleep(0.3)  # s: between two checkpoints (one a second at most), so the world has ticks to replay
            os.kill(pids["world"], signal.SIGKILL)
        printed, _ = foreign.communicate(timeout=RUN)
        assert world.wait(RUN) == 0, (tmp_path / "world.log").read_text()[-3000:]
        assert natives.wait(RUN) == 0, (tmp_path / "robots.log").read_text()[-3000:]
    assert foreign.returncode == 0, (tmp_path / "r05.log").read_text()[-3000:]
    return out, json.loads(printed.strip().splitlines()[-1])


def test_a_robot_written_from_the_protocol_doc_runs_with_native_robots(tmp_path: Path) -> None:
    out, mine = swarm_with_foreign_r05(tmp_path, STEPS, SEED)
    assert mine["frames"] == mine["acts"] == STEPS and mine["late_frames"] == 0
    assert not {k: v for k, v in mine.items() if k.startswith("rejected") and v}, mine
    assert 0 < mine["queries_made"] == mine["queries_answered"], mine  # it met natives, and each answered

    summary = json.loads((out / "summary.json").read_text())
    assert summary["final_tick"] == STEPS
    world_counters = summary["world_counters"]
    assert world_counters["acts"] == world_counters["frames_sent"] == ROBOTS * STEPS  # none missing or late
    assert world_counters["acts_missing"] == 0 and summary["world_rejected"] == {}
    assert summary["robot_rejected"] == 0  # the natives took every public state r05 sent them
    answered_by_r05 = sum(peers.get("r05", 0) for peers in summary["genome_peers_answered"].values())
    assert answered_by_r05 == mine["queries_served"] > 0
    assert summary["robots_reporting"] == ROBOTS - 1  # r05 writes no robot.json: it has no folder here
    assert "5 of 6 robots' folders are here" in (tmp_path / "world.log").read_text()  # and the world's part says so


@pytest.mark.slow
def test_with_the_example_as_one_robot_a_world_killed_mid_run_gives_the_uninterrupted_trace(tmp_path: Path) -> None:
    """The restart rules of docs/protocol.md, followed by a robot of another codebase: with the world
    SIGKILLed and restarted from its checkpoint, r05 takes the replay and returns to its kept state as the
    natives return to theirs, and the run ends with the trace of the run that was not killed."""
    whole, _ = swarm_with_foreign_r05(tmp_path / "whole", 3000, 5)
    killed, mine = swarm_with_foreign_r05(tmp_path / "killed", 3000, 5, kill_world_at=1200)
    s_whole, s_killed = (json.loads((folder / "summary.json").read_text()) for folder in (whole, killed))
    assert s_killed["world_resumes"] == 1 and s_killed["robot_rollbacks"] >= 1, s_killed  # the test tested it
    assert mine["frames"] > 3000 and mine["late_frames"] == 0  # r05 took the replayed ticks too
    assert s_killed["trace_sha256"] == s_whole["trace_sha256"]


def test_the_worlds_part_does_not_wait_for_the_report_of_a_robot_with_no_folder_here(tmp_path: Path) -> None:
    """A robot elsewhere, or of another codebase, writes no robot.json here: the world's part waited its
    ROBOT_REPORT_WAIT (10 s) for it at the end of every such run."""
    (tmp_path / "robots" / "r00").mkdir(parents=True)
    (tmp_path / "robots" / "r00" / "robot.json").write_text("{}")
    begun = time.monotonic()
    wait_for_robot_reports(tmp_path, ["r00", "r01"], timeout=30.0)  # s: far above the instant it should take
    assert time.monotonic() - begun < 5.0  # s: the old wait took the whole 30
    (tmp_path / "robots" / "r01").mkdir()  # a robot of this folder that has not written its report yet
    begun = time.monotonic()
    wait_for_robot_reports(tmp_path, ["r00", "r01"], timeout=1.0)  # s: short, since it is waited out in full
    assert time.monotonic() - begun >= 1.0


def test_the_worlds_part_waits_only_for_robots_the_world_held_at_its_end(tmp_path: Path) -> None:
    """A robot of this folder killed for good (past its restart budget, its host lost) writes no robot.json:
    the world's part waited its whole ROBOT_REPORT_WAIT (10 s) for it, at the end of every such run."""
    ids = ["r00", "r01", "r02"]
    assert present_at_end(tmp_path, ids) == ids  # no summary: a world of an older version, all are waited for
    (tmp_path / "summary.json").write_text(json.dumps({"robots_present_at_end": ["r02", "r00", 7]}))
    assert present_at_end(tmp_path, ids) == ["r00", "r02"]
    (tmp_path / "summary.json").write_text(json.dumps({"robots_present_at_end": "r01"}))  # not a list: all
    assert present_at_end(tmp_path, ids) == ids


def _example() -> ModuleType:
    spec = importlib.util.spec_from_file_location("foreign_robot", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Query:
    """A genome query as the example's queryable callback sees it (what it reads, and its two answers)."""

    def __init__(self, parameters: str) -> None:
        self.parameters, self.key_expr, self.answers = zenoh.Parameters(parameters), "k", []

    def reply(self, key: str, payload: bytes) -> None:
        self.answers.append(("ok", msgpack.unpackb(payload)["tick"]))

    def reply_err(self, text: str) -> None:
        self.answers.append(("err", text))


def _robot_at_tick_11(fr: ModuleType, checkpoint: int) -> Any:
    """The example's robot, on a session of its own that reaches nobody, after frames 0..11."""
    args = argparse.Namespace(id="r05", swarm="unit", seed=7, query_timeout=0.1, connect=[],
                              listen=["tcp/127.0.0.1:0"])
    robot = fr.ForeignRobot(args)
    robot.omega_max, robot.log_every, robot.maturity, robot.genes = 0.78, 1000, 3, 88
    robot.genome = fr.random_genome(6, 32, np.random.default_rng(0))
    robot.store_public(-1)
    robot.kept[-1] = (robot.rng.getstate(), 0.0, 0, robot.history[-1])
    for t in range(12):
        robot.on_sense(_frame(fr, t, checkpoint=t == checkpoint))
    return robot


def _frame(fr: ModuleType, tick: int, checkpoint: bool = False, met: list | None = None) -> bytes:
    fields = dict(robot="r05", tick=tick, x=1.0, y=1.0, heading=0.0, quadrants=[0] * 4, dirt=0.0, collision=False,
                  zone=0, reward=1.0, met=met or [])
    return fr.pack("sense", **fields, **({"checkpoint": True} if checkpoint else {}))


def _token(kind: str) -> SimpleNamespace:
    return SimpleNamespace(kind=getattr(zenoh.SampleKind, kind))


def test_the_example_returns_to_its_checkpoint_when_a_restarted_world_replays() -> None:
    """As docs/protocol.md's Restarts and 'Writing a robot' say: the dead world's last frame, handled after its
    token vanished, does not use up the one frame taken whatever its tick; the replay then takes the robot
    back to its state kept at the checkpoint, turns included, and peers asking for that tick get it."""
    fr = _example()
    robot = _robot_at_tick_11(fr, checkpoint=5)
    try:
        asked = _Query("tick=5")  # a native already back at tick 5 asks, before this robot has seen the replay
        robot.on_genome_query(asked)
        assert asked.answers == [("ok", 5)]  # from the kept checkpoint: tick 5 is long out of the 4-tick history
        state_after_5 = robot.kept[5][:3]
        robot.on_world_token(_token("DELETE"))
        robot.on_sense(_frame(fr, 12))  # the dead world's last frame, still in the inbox
        robot.on_world_token(_token("PUT"))  # the restarted world's token, before its first frame
        robot.on_sense(_frame(fr, 6))  # it replays from its checkpoint of tick 5
        assert robot.counters["late_frames"] == 0 and robot.last_tick == 6
        assert robot.age == state_after_5[2] + 1 and robot.cleaned == state_after_5[1] + 1.0
        assert list(robot.kept) == [-1, 5]
        robot.on_sense(_frame(fr, 6))  # the free pass is used up: the same tick again is a late frame
        assert robot.counters["late_frames"] == 1
    finally:
        robot.close()


def test_the_example_counts_a_frame_with_a_bad_robot_id_in_met_and_carries_on() -> None:
    """A `met` entry that is no robot id would make a bad key expression for the query: a rejected frame,
    not a crash (docs/protocol.md: a bad payload never stops a process)."""
    fr = _example()
    robot = _robot_at_tick_11(fr, checkpoint=5)
    try:
        for bad in ("", "a#b", "a$b", "r 1", 7):
            robot.on_sense(_frame(fr, 12, met=[bad]))
        assert robot.counters["rejected_sense"] == 5 and robot.last_tick == 11
        robot.on_sense(_frame(fr, 12))
        assert robot.last_tick == 12
    finally:
        robot.close()
