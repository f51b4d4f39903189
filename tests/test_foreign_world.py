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


def test_robots_of_this_package_run_a_whole_run_under_a_world_written_from_the_protocol_doc(tmp_path):
    (tmp_path / "small.toml").write_text(SMALL)
    flags = ["--scenario", str(tmp_path / "small.toml"), "--robots", str(ROBOTS), "--steps", str(STEPS),
             "--seed", str(SEED)]
    subprocess.run(swarm_cmd("sim", *flags, "--out", str(tmp_path / "plan"), "--quiet"), check=True,
                   capture_output=True, timeout=RUN)  # only for its config.json, which the world serves on `run`
    config, endpoint = tmp_path / "plan" / "config.json", f"tcp/127.0.0.1:{free_port()}"
    world = subprocess.Popen([sys.executable, str(EXAMPLE), "--run-config", str(config), "--swarm", "fw", "-l",
                              endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True)
    robots = [subprocess.Popen(swarm_cmd("robot", "--id", f"r{i:02d}", "--run-config", str(config), "--swarm",
                                         "fw", "--state-dir", str(tmp_path / "robots" / f"r{i:02d}"), "-e", endpoint),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
              for i in range(ROBOTS)]
    try:
        out, _ = world.communicate(timeout=RUN)
        codes = [r.wait(RUN) for r in robots]
    finally:
        for p in (world, *robots):
            if p.poll() is None:
                p.kill()
                p.wait(10)
    assert world.returncode == 0, out[-3000:]
    assert codes == [0] * ROBOTS, [r.stderr.read()[-2000:] for r in robots]
    counters = json.loads(out[out.index("{"):])
    assert counters["ticks"] == STEPS and counters["acts"] == counters["frames_sent"] == ROBOTS * STEPS
    assert counters["acts_missing"] == counters["acts_rejected"] == counters["acts_late"] == 0
    reports = [json.loads((tmp_path / "robots" / f"r{i:02d}" / "robot.json").read_text()) for i in range(ROBOTS)]
    for report in reports:
        c = report["counters"]
        assert c["frames"] == STEPS and c["late_frames"] == 0 and c["rejected"] == 0 and report["rejected"] == {}
        assert c["queries_failed"] == 0 and report["last_tick"] == STEPS - 1
    made = sum(r["counters"]["queries_made"] for r in reports)
    assert made == sum(r["counters"]["queries_served"] for r in reports) > 0  # they met, robot to robot
