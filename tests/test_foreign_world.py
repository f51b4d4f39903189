"""Robots of this package under a world of another codebase: examples/foreign_world.py, written from
docs/protocol.md alone (standard library, zenoh, msgpack and numpy; its own arena, dirt and motion),
steps four `swarm robot` processes through a whole run, and they take every frame, meet, swap genomes
robot to robot and leave on its `control end`, with nothing rejected on either side."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from procs import free_port, swarm_cmd

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "foreign_world.py"
ROBOTS, STEPS, SEED = 4, 2000, 3
RUN = 240  # s for the whole run: about 8 s here (the robots' start-up, then ~700 ticks/s), more on a loaded CI
SMALL = "width = 16\nheight = 12\nrobots = 4\nsteps = 2000\n"  # small enough that four robots meet often


def plan(tmp_path: Path, seed: int) -> Path:
    """The run's config.json, as `swarm sim` writes it (the world serves it on `run`)."""
    (tmp_path / "small.toml").write_text(SMALL)
    out = tmp_path / f"plan-{seed}"
    subprocess.run(swarm_cmd("sim", "--scenario", str(tmp_path / "small.toml"), "--robots", str(ROBOTS), "--steps",
                             str(STEPS), "--seed", str(seed), "--out", str(out), "--quiet"),
                   check=True, capture_output=True, timeout=RUN)
    return out / "config.json"


def run(tmp_path: Path, world_config: Path, robots_config: Path, *world_flags: str) -> tuple[int, str, list[int]]:
    """The foreign world and ROBOTS `swarm robot` processes: its status and output, and theirs."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    world = subprocess.Popen([sys.executable, str(EXAMPLE), "--run-config", str(world_config), "--swarm", "fw",
                              "-l", endpoint, *world_flags], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, start_new_session=True)
    robots = []
    for i in range(ROBOTS):
        with open(tmp_path / f"r{i:02d}.log", "wb") as log:  # a file, not a pipe nobody reads until the end
            robots.append(subprocess.Popen(
                swarm_cmd("robot", "--id", f"r{i:02d}", "--run-config", str(robots_config), "--swarm", "fw",
                          "--state-dir", str(tmp_path / "robots" / f"r{i:02d}"), "-e", endpoint),
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
    try:
        out, _ = world.communicate(timeout=RUN)
        codes = [r.wait(RUN) for r in robots]
    finally:
        for p in (world, *robots):
            if p.poll() is None:
                p.kill()
                p.wait(10)
    return world.returncode, out, codes


def test_robots_of_this_package_run_a_whole_run_under_a_world_written_from_the_protocol_doc(tmp_path: Path) -> None:
    config = plan(tmp_path, SEED)
    status, out, codes = run(tmp_path, config, config)
    assert status == 0, out[-3000:]
    assert codes == [0] * ROBOTS, [(tmp_path / f"r{i:02d}.log").read_text()[-2000:] for i in range(ROBOTS)]
    counters = json.loads(out[out.index("{"):])
    assert counters["ticks"] == STEPS and counters["acts"] == counters["frames_sent"] == ROBOTS * STEPS
    assert counters["acts_missing"] == counters["acts_rejected"] == counters["acts_late"] == 0
    assert counters["run_queries"] >= ROBOTS  # each robot checked the run (a silent world is taken on trust)
    reports = [json.loads((tmp_path / "robots" / f"r{i:02d}" / "robot.json").read_text()) for i in range(ROBOTS)]
    for report in reports:
        c = report["counters"]
        assert c["frames"] == STEPS and c["late_frames"] == 0 and c["rejected"] == 0 and report["rejected"] == {}
        assert c["queries_failed"] == 0 and report["last_tick"] == STEPS - 1
    made = sum(r["counters"]["queries_made"] for r in reports)
    assert made == sum(r["counters"]["queries_served"] for r in reports) > 0  # they met, robot to robot


def test_robots_refuse_a_foreign_world_that_serves_another_run(tmp_path: Path) -> None:
    """The run check holds against a world of another codebase: its `run` reply names another run (here
    another seed), and every robot leaves with status 4 instead of going on in it, without one act: a frame
    that comes before the check's answer waits for it (before, 3 acts in one CI run of seven)."""
    # --start-timeout 20 s: the robots come and go within a few; --hold-timeout 1 s: then the world ends
    status, out, codes = run(tmp_path, plan(tmp_path, SEED + 1), plan(tmp_path, SEED), "--start-timeout", "20",
                             "--hold-timeout", "1")
    assert codes == [4] * ROBOTS, [(tmp_path / f"r{i:02d}.log").read_text()[-2000:] for i in range(ROBOTS)]
    assert all("runs another run" in (tmp_path / f"r{i:02d}.log").read_text() for i in range(ROBOTS))
    counters = json.loads(out[out.index("{"):])
    # the world ends for want of robots within a few ticks (2 in the CI run with 3 acts). A robot mostly ends its
    # run check before it would declare itself (it first asks the world whether it has a robot of its id), so the
    # world sees some of them come and go, or none
    assert status == 1 and counters["robots_left"] == counters["robots_joined"] <= ROBOTS, out[-3000:]
    assert counters["ticks"] <= 3, out[-3000:]
    assert counters["acts"] == 0, out[-3000:]
