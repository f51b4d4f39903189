"""Chaos over real processes: a supervised swarm under a seeded fault schedule loses nothing."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from procs import folder_holder

from swarm.chaos import ChaosRun
from swarm.chaos_schedule import Fault, make_schedule

ROBOTS = [f"r{i:02d}" for i in range(6)]


def test_the_schedule_is_a_function_of_its_seed() -> None:
    kw = dict(duration=120, robots=ROBOTS, kill_every=10, pause_every=40, kill_world_at=(60,), hosts=("h2", "h3"),
              partition_every=50)
    a, b, c = make_schedule(7, **kw), make_schedule(7, **kw), make_schedule(8, **kw)
    assert a == b and a != c
    kills = [f for f in a if f.kind == "kill-robot"]
    assert [f.at for f in kills] == [10.0 * k for k in range(1, 12)]
    assert {f.kind for f in a} == {"kill-robot", "pause-robot", "kill-world", "partition-host"}
    assert all(f.target in ROBOTS for f in a if f.kind in ("kill-robot", "pause-robot"))


@pytest.mark.slow
def test_kills_a_pause_and_a_world_kill_lose_nothing(tmp_path: Path) -> None:
    """50 s: a robot SIGKILLed every 8 s, one paused for 6 s, the world SIGKILLed once; then SIGTERM."""
    lease_ms = 2000  # low, so a paused robot is noticed within the test (the default is 10 s)
    deadline = 1.0  # seconds the lockstep world waits for a tick's actions
    schedule = make_schedule(11, 50, ROBOTS, kill_every=8) + [
        Fault(20.0, "pause-robot", "r02", seconds=6.0),  # longer than the lease: the robot must be seen to leave
        Fault(35.0, "kill-world", "world"),
    ]
    swarm = ["--robots", "6", "--steps", "1000000", "--seed", "4", "--deadline", str(deadline),
             "--lease-ms", str(lease_ms)]
    run = ChaosRun(tmp_path / "chaos", swarm, sorted(schedule, key=lambda f: f.at), deadline=deadline,
                   lease=lease_ms / 1000, robots=ROBOTS)
    report = run.run(50)
    detail = json.dumps({k: report[k] for k in ("back_seconds", "pauses", "exit_seconds", "tick_wait_max_ms",
                                                "genomes_lost", "lineage_problems", "missing_at_end",
                                                "tick_wait_p50_ms")})
    assert report["passed"], f"{report['ok']} {detail}"
    assert not report["skipped"], report["skipped"]  # every check looked at something
    assert report["kills"] == 6 and report["genomes_checked"] == 6, detail
    assert report["world_resumes"] == 1 and report["restarts"] == 7
    assert report["robot_rollbacks"] >= 1  # the robots up at the world's kill went back to its checkpoint with it
    (pause,) = report["pauses"]
    assert pause["absent_after"] <= lease_ms / 1000 + 0.5, detail  # 0.5 s: the lease's own check interval
    assert pause["back_after_continue"] <= 1.0, detail
    assert report["final_tick"] > report["ticks_run"] > 0  # the restarted world carried on from its checkpoint
    # every unanswered query is named by its peer, across the robots' kills and restarts
    summary = json.loads((tmp_path / "chaos" / "summary.json").read_text())
    unanswered = sum(n for peers in summary["genome_peers_unanswered"].values() for n in peers.values())
    assert unanswered == summary["genome_queries_failed"], summary["genome_peers_unanswered"]


def _chaos(out: Path, *run_args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm.cli", "chaos", "--duration", "5", "--out", str(out), "--",
                           *run_args], capture_output=True, text=True, timeout=120)


def test_chaos_signals_no_process_of_an_earlier_runs_file_and_its_swarms_refusal_is_one_line(tmp_path: Path) -> None:
    """An earlier run's processes.json lists pids that others may hold by now (here a live `sleep`):
    the harness must not take them for its swarm's. Its swarm refused (--ids without --only robots) is
    that swarm's own line, not a traceback."""
    out = tmp_path / "chaos"
    out.mkdir()
    bystander = subprocess.Popen(["sleep", "120"])
    try:
        (out / "processes.json").write_text(json.dumps({"pids": {"world": bystander.pid, "r00": bystander.pid}}))
        (out / "metrics.csv").write_text("tick\n")
        r = _chaos(out, "--ids", "r00")
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert "the swarm run exited with status 2 before it started: --ids picks the robots of one host" \
            in r.stderr, r.stderr
        assert bystander.poll() is None  # neither killed, nor stopped
    finally:
        bystander.kill()
        bystander.wait(30)


def test_chaos_into_a_folder_a_run_is_writing_is_refused_before_it_writes_or_signals_anything(tmp_path: Path) -> None:
    out = tmp_path / "busy"
    out.mkdir()
    with folder_holder(out, ".run-all.lock", "swarm run") as holder:
        (out / "processes.json").write_text(json.dumps({"pids": {"world": holder.pid}}))
        r = _chaos(out, "--robots", "5")
        assert r.returncode == 2 and f"in use by another swarm run (pid {holder.pid})" in r.stderr, r.stderr
        assert holder.poll() is None and not list(out.glob("chaos_*"))
        assert "chaos_schedule.json" not in r.stdout + r.stderr  # no line naming a file it never wrote


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_a_stopped_harness_stops_its_swarm_and_leaves_no_process_behind(tmp_path: Path, sig: str) -> None:
    """The harness's swarm runs in a session of its own: a SIGTERM killed the harness outright and left the swarm
    running for ever (a user's audit). SIGTERM now stops it as Ctrl-C does; a SIGKILLed harness's swarm run gets
    SIGTERM from the kernel (its parent-death signal)."""
    import os
    import signal
    import time

    from swarm.supervisor import run_pids

    out = tmp_path / "chaos"
    proc = subprocess.Popen([sys.executable, "-m", "swarm.cli", "chaos", "--duration", "300", "--kill-every", "100",
                             "--out", str(out), "--", "--robots", "3", "--steps", "10000000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    pids: dict[str, int] = {}
    try:
        for _ in range(1200):  # 120 s at most for 4 processes to start on a loaded machine (it takes ~5)
            log = out / "chaos_log.jsonl"
            if log.exists() and '"started"' in log.read_text():
                pids = run_pids(out)
                break
            time.sleep(0.1)
        assert set(pids) == {"world", "r00", "r01", "r02"}, pids
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=30)  # s: the harness waits 10 s at most for its swarm
        gone_by = time.monotonic() + 15  # s: a swarm run stops everything within 5 s of its SIGTERM
        while time.monotonic() < gone_by and any(os.path.exists(f"/proc/{pid}") for pid in pids.values()):
            time.sleep(0.1)
        assert not [name for name, pid in pids.items() if os.path.exists(f"/proc/{pid}")], (pids, err)
        if sig == "SIGTERM":
            assert proc.returncode == 128 + signal.SIGTERM and "Traceback" not in err, err
            assert "chaos: interrupted; the swarm is stopped" in err and "stopped by SIGTERM" in err, err
    finally:  # on a failure: every process whose command line names this folder (the swarm run's restarts too)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        subprocess.run(["pkill", "-KILL", "-f", str(out)], check=False)
