"""A robot of another codebase joins a swarm: examples/foreign_robot.py, written from docs/protocol.md
alone (standard library, zenoh, msgpack and numpy; nothing of this package), runs as one robot of a real
swarm beside robots of this package, and neither side stalls, rejects or misses the other."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import time
from pathlib import Path

from procs import free_port, running

from swarm.run_end import wait_for_robot_reports

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "foreign_robot.py"
ALLOWED = {"__future__", "argparse", "json", "queue", "random", "re", "sys", "threading", "time", "collections",
           "typing", "msgpack", "numpy", "zenoh"}
RUN = 180  # s for 600 lockstep ticks of 6 robot processes: about 15 s here, far more on a loaded 2-core machine
STEPS, SEED, ROBOTS = 600, 7, 6  # seed 7: the foreign robot r05 meets natives a few times in 600 ticks


def test_the_example_imports_nothing_of_this_package():
    tree = ast.parse(EXAMPLE.read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    imported |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported <= ALLOWED, imported - ALLOWED


def test_a_robot_written_from_the_protocol_doc_runs_with_native_robots(tmp_path):
    out, endpoint = tmp_path / "run", f"tcp/127.0.0.1:{free_port()}"
    common = ["--robots", str(ROBOTS), "--steps", str(STEPS), "--seed", str(SEED), "--swarm", "foreign",
              "--out", str(out), "--quiet"]
    with running("run", "--only", "world", *common, "-l", endpoint, log=tmp_path / "world.log") as world, \
            running("run", "--only", "robots", "--ids", "r00-r04", *common, "-e", endpoint,
                    log=tmp_path / "robots.log") as natives:
        foreign = subprocess.run([sys.executable, str(EXAMPLE), "--swarm", "foreign", "--id", "r05", "--seed",
                                  str(SEED), "-e", endpoint], capture_output=True, text=True, timeout=RUN,
                                 cwd=tmp_path)
        assert world.wait(RUN) == 0, (tmp_path / "world.log").read_text()[-3000:]
        assert natives.wait(RUN) == 0, (tmp_path / "robots.log").read_text()[-3000:]
    assert foreign.returncode == 0, foreign.stderr[-3000:]
    mine = json.loads(foreign.stdout.strip().splitlines()[-1])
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


def test_the_worlds_part_does_not_wait_for_the_report_of_a_robot_with_no_folder_here(tmp_path):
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
