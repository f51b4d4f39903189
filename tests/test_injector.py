"""Malformed input over real processes and real Zenoh: a swarm in real-time mode, the injector in its
own process feeding bad payloads to every key the world and each robot read. No process may exit,
every bad payload must be counted as rejected, resident memory must stay flat, and the run must
finish normally.

The CI variant sends a few hundred payloads on each key. The soak (10,000 on each key, a few
minutes) runs with ASICO_SOAK=1: `ASICO_SOAK=1 .venv/bin/pytest -q tests/test_injector.py -k soak -s`.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from procs import pid_alive, read_json, running, ticks_done, wait_for

from swarm.supervisor import rss_mb

pytestmark = pytest.mark.slow

ROBOTS = ["r00", "r01", "r02"]
TICK_HZ = 20  # real time: the world never waits, so nothing the injector does can stall it
WARM_UP_TICKS = 100  # 5 s at 20 Hz: imports done, sessions linked, memory at its working size
RSS_GROWTH_MB = 20.0  # the bound on resident memory growth under bad input
# A robot's frame and control inboxes hold 16 items: a robot stalled for longer than 16 / rate (a
# loaded 2-core box stalls processes for up to ~0.7 s) drops the oldest, and counts them. Those few
# are accounted for exactly; this bounds them, so a pacing that does not work cannot hide.
MAX_DROPPED_FRACTION = 0.1
# A small arena where the robots meet often, so they ask each other for genomes (and get the fake
# peers' bad replies) several times a second; the paper's arena gives one meeting a minute.
SCENARIO = """\
description = "three robots that meet often: the injector test's arena"
width = 12
height = 10
robots = 3
steps = 8000
meet_range = 4.0
"""


def _inject_and_check(tmp_path: Path, count: int, rate: float, replies_per_query: int, steps: int) -> dict:
    """Run the swarm and the injector; check everything the issue asks; return the figures."""
    scenario, out = tmp_path / "meet.toml", tmp_path / "run"
    scenario.write_text(SCENARIO)
    swarm = f"inject{os.getpid()}"  # no other test's swarm shares these keys
    with running("run", "--scenario", str(scenario), "--robots", "3", "--steps", str(steps), "--seed", "5",
                 "--tick-hz", str(TICK_HZ), "--swarm", swarm, "--restart", "never", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log") as proc:
        procs = wait_for(lambda: read_json(out / "processes.json"), 60, "processes.json")  # 60 s: a loaded box
        pids = procs["pids"]
        wait_for(lambda: ticks_done(out) >= WARM_UP_TICKS, 60, f"{WARM_UP_TICKS} ticks")
        before = {name: rss_mb(pid) for name, pid in pids.items()}
        # the injector gets the run's length in seconds at most; it normally needs count / rate plus a few
        budget = steps / TICK_HZ
        inj = subprocess.run([sys.executable, "-m", "swarm.injector", "--swarm", swarm, "--target", "world",
                              *[f for rid in ROBOTS for f in ("--target", rid)], "--robots", "3",
                              "--count", str(count), "--seed", "11", "--rate", str(rate),
                              "--replies-per-query", str(replies_per_query), "--max-seconds", str(budget),
                              "-e", procs["endpoint"]],
                             capture_output=True, text=True, timeout=budget + 60)
        assert inj.returncode == 0, inj.stderr
        report = json.loads(inj.stdout)
        after = {name: rss_mb(pid) for name, pid in pids.items()}
        ticks_at_end = ticks_done(out)
        alive = {name: pid_alive(pid) for name, pid in pids.items()}
        assert proc.wait(steps / TICK_HZ + 120) == 0, (tmp_path / "run.log").read_text()
    assert ticks_at_end < steps, "the run ended before the injector did: give it more --steps"
    assert all(alive.values()), f"processes gone during the injection: {alive}"
    assert report["complete"], {k: v["sent"] for k, v in report["keys"].items()}
    assert all(v["sent"] == count for v in report["keys"].values())

    s = json.loads((out / "summary.json").read_text())
    assert s["ticks_run"] == steps and s["restarts"] == 0 and s["dead"] == []
    assert all(code == 0 for code in s["robot_exit_codes"].values())
    expected = report["expected_rejections"]
    assert s["world_rejected"] == expected["world"]  # every bad act and every bad liveliness key
    public, dropped_bad = 0, {}
    for rid in ROBOTS:
        info = json.loads((out / "robots" / rid / "robot.json").read_text())
        rejected, inbox, counters = dict(info["rejected"]), info["inbox_dropped"], info["counters"]
        public += rejected.pop("public", 0)
        assert set(rejected) == set(expected[rid]), rid
        real_frames_lost = steps - counters["frames"] - counters["late_frames"]  # a frame a tick, every tick
        dropped = {"sense": inbox["frames"] - real_frames_lost, "control": inbox["controls"],
                   "genome_query": 0}  # queries are answered on the receive thread: never queued, never dropped
        for kind, sent in expected[rid].items():  # every bad payload: rejected, or dropped by a full inbox
            assert rejected[kind] + dropped[kind] == sent, (rid, kind, rejected[kind], dropped[kind])
            assert dropped[kind] <= MAX_DROPPED_FRACTION * sent, (rid, kind, dropped[kind])
        assert counters["rejected"] == sum(info["rejected"].values())
        dropped_bad[rid] = dropped
    # a fake peer's replies go to whichever robot asked: only the total is known
    assert public == report["public_replies_sent"] == count * len(ROBOTS)
    growth = {name: after[name] - before[name] for name in pids}
    assert all(g < RSS_GROWTH_MB for g in growth.values()), growth
    return {"per_key": {k: v["sent"] for k, v in report["keys"].items()}, "world_rejected": s["world_rejected"],
            "robots_rejected": {rid: read_json(out / "robots" / rid / "robot.json")["rejected"] for rid in ROBOTS},
            "rss_before_mb": before, "rss_after_mb": after, "injector_seconds": report["seconds"],
            "ticks_run": s["ticks_run"], "missing_fraction": s.get("missing_fraction"),
            "dropped_by_full_inboxes": dropped_bad, "world_lateness_max_ms": s.get("lateness_max_ms"),
            "kinds": {k: v["kinds"] for k, v in report["keys"].items()}}


def test_bad_input_on_every_key_is_counted_and_harmless(tmp_path: Path) -> None:
    # 300 a key at 50 a second: 6 s of injection; 35 s of run leave room for start-up and a loaded box
    _inject_and_check(tmp_path, count=300, rate=50.0, replies_per_query=20, steps=700)


@pytest.mark.skipif(os.environ.get("ASICO_SOAK") != "1", reason="the 10,000-a-key soak takes minutes: ASICO_SOAK=1")
def test_soak_10000_bad_payloads_on_every_key(tmp_path: Path) -> None:
    # 10,000 a key at 50 a second: 200 s; 50 replies a query need 200 robot queries a fake peer;
    # 300 s of run (6000 ticks) leave room for start-up and the injector's last replies
    figures = _inject_and_check(tmp_path, count=10_000, rate=50.0, replies_per_query=50, steps=6000)
    print(json.dumps(figures, indent=1))
