"""Crashes over real processes, each with its own Zenoh session: a world SIGKILLed mid-run, and a whole
swarm frozen and killed at once (a power loss: nobody saves on the way out). A restarted world
replays from its last checkpoint, and each robot returns to the state it kept at that checkpoint
(Sense.checkpoint), so both runs end with the trace, lineage and metrics of `swarm sim`."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from procs import pid_alive, read_json, running, swarm_cmd, ticks_done, wait_for

pytestmark = pytest.mark.slow

# Timeouts are ceilings for a loaded 2-core CI machine, not expectations (see test_distributed.py)
STARTED = 60  # s until processes.json is written: 7 interpreters importing numpy and zenoh (~3 s idle)
TICKING = 120  # s until 1200 ticks have run and the world has checkpointed (~4 s idle)
RUN = 300  # s for the whole 3000-tick run, restart included (~10 s idle)

ARGS = ["--robots", "6", "--steps", "3000", "--seed", "5", "--quiet"]
KILL_AFTER = 1200  # ticks: past the world's first checkpoints (one a second at most), well before the end
# s: the kill lands between two checkpoints. Without it, it came right as the metrics row of tick 1200 was
# written, which is also when the world checkpoints (both every 100 ticks): once in CI the world was killed
# just after writing that checkpoint, so it had nothing to replay and the robots nothing to return to
BETWEEN_CHECKPOINTS = 0.3
# s until a killed launcher's children have all exited: the world's tick in hand, its results (~1 s idle), then
# the robots, which wait for the world's end (at most swarm.processes.ORPHAN_GRACE, 10 s)
ORPHANS_GONE = 60
# s the world stays paused after its launcher's kill: a robot told to stop at once is gone by then (~0.3 s idle),
# and one that waits for its world's end waits up to 10 s
HELD = 3.0
# a lockstep deadline past the pause: the world is paused as it waits for a tick's acts, and with the 2 s default
# its wait ran out in the pause, and the acts already in were counted missing (once in CI)
PAUSED_PACE = ["--deadline", "30"]
STOPPED = 30  # s for a router to close its session and exit once it stops (~0.1 s idle)
TOKEN_SEEN = 30  # s at most for a client's liveliness token to reach its router over loopback (~10 ms idle)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    subprocess.run(swarm_cmd("sim", *ARGS, "--out", str(out)), check=True, capture_output=True, timeout=RUN)
    return out


def checkpointed(out: Path) -> bool:
    return (out / "world_checkpoint.npz").exists() and ticks_done(out) >= KILL_AFTER


def wait_for_mid_run(out: Path) -> None:
    wait_for(lambda: checkpointed(out), TICKING, f"{KILL_AFTER} ticks and a world checkpoint")
    time.sleep(BETWEEN_CHECKPOINTS)


def assert_uninterrupted(out: Path, sim: Path) -> None:
    s_run, s_sim = (json.loads((folder / "summary.json").read_text()) for folder in (out, sim))
    assert s_run["steps_run"] == 3000 and not s_run["interrupted"] and s_run["world_resumes"] == 1
    rollbacks = {f.name: json.loads((f / "robot.json").read_text())["rollbacks"] for f in (out / "robots").iterdir()}
    assert sum(rollbacks.values()) >= 1, rollbacks  # the world's replay took robots back: the test tested it
    assert s_run["trace_sha256"] == s_sim["trace_sha256"]
    for name in ("lineage.csv", "metrics.csv"):
        assert (out / name).read_text() == (sim / name).read_text(), name


def test_a_world_killed_mid_run_is_restarted_and_the_run_gives_the_uninterrupted_trace(tmp_path: Path,
                                                                                       sim: Path) -> None:
    out = tmp_path / "run"
    with running("run", *ARGS, "--out", str(out), log=tmp_path / "run.log") as proc:
        pids = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")["pids"]
        wait_for_mid_run(out)
        os.kill(pids["world"], signal.SIGKILL)
        assert proc.wait(RUN) == 0, (tmp_path / "run.log").read_text()
    assert_uninterrupted(out, sim)


def test_a_swarm_that_lost_its_power_resumes_to_the_uninterrupted_trace(tmp_path: Path, sim: Path) -> None:
    out = tmp_path / "run"
    with running("run", *ARGS, "--out", str(out), log=tmp_path / "first.log") as proc:
        pids = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")["pids"]
        wait_for_mid_run(out)
        # frozen first, the parent before its children: none of them restarts, saves or leaves on the way out
        for pid in [proc.pid, *pids.values()]:
            os.kill(pid, signal.SIGSTOP)
        for pid in [*pids.values(), proc.pid]:
            os.kill(pid, signal.SIGKILL)
        proc.wait(RUN)
    assert not (out / "summary.json").exists()
    again = subprocess.run(swarm_cmd("run", *ARGS, "--out", str(out), "--resume"), capture_output=True, text=True,
                           timeout=RUN)
    assert again.returncode == 0, again.stderr
    assert_uninterrupted(out, sim)


def test_a_launcher_killed_mid_run_leaves_a_run_that_resumes_to_the_uninterrupted_trace(tmp_path: Path,
                                                                                       sim: Path) -> None:
    """SIGKILL of `swarm run` alone: the kernel signals its children (their parent-death signal). The world
    stops and ends the tick in hand; the robots stop only once it has, so every act of that tick comes in and
    the resumed run is the uninterrupted one. When all of them had SIGTERM, some robots left mid-tick: 7 of 17
    such kills in a stress test forked the run, with status 0 and no word. Here the world is paused across
    the kill, so that robots that did not wait for it would be gone before it goes on."""
    out = tmp_path / "run"
    with running("run", *ARGS, *PAUSED_PACE, "--out", str(out), log=tmp_path / "first.log") as proc:
        pids = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")["pids"]
        wait_for_mid_run(out)
        os.kill(pids["world"], signal.SIGSTOP)  # its parent-death signal waits for the SIGCONT
        proc.kill()
        proc.wait(RUN)
        time.sleep(HELD)
        gone = [rid for rid, pid in pids.items() if rid != "world" and not pid_alive(pid)]
        os.kill(pids["world"], signal.SIGCONT)
        assert not gone, f"robots {gone} left before their world had stopped"
        wait_for(lambda: not any(pid_alive(pid) for pid in pids.values()), ORPHANS_GONE, "the children's exit")
    world = json.loads((out / "summary.json").read_text())["world_counters"]  # the world's own: no merge came
    assert world["acts"] == world["frames_sent"] and world["acts_missing"] == 0, world
    again = subprocess.run(swarm_cmd("run", *ARGS, *PAUSED_PACE, "--out", str(out), "--resume"), capture_output=True,
                           text=True, timeout=RUN)
    assert again.returncode == 0, again.stderr
    s_run, s_sim = (json.loads((folder / "summary.json").read_text()) for folder in (out, sim))
    assert s_run["steps_run"] == 3000 and s_run["world_resumes"] == 1
    assert s_run["trace_sha256"] == s_sim["trace_sha256"]
    for name in ("lineage.csv", "metrics.csv"):
        assert (out / name).read_text() == (sim / name).read_text(), name


# a world of swarm `default` as far as a router can tell: its liveliness token, through the router
WORLD_TOKEN = """
import sys, zenoh
conf = '{mode: "client", connect: {endpoints: ["%s"]}, scouting: {multicast: {enabled: false}}}'
session = zenoh.open(zenoh.Config.from_json5(conf))
token = session.liveliness().declare_token("asico/default/alive/world")
print("ready", flush=True)
sys.stdin.read()
"""


def wait_for_world_token(endpoint: str) -> None:
    """Until the router at `endpoint` answers for the world's token: a fixed second was all that had it there
    before the router was orphaned, and a token later than the router's 1 s with no world stopped it."""
    import zenoh

    from swarm.processes import _a_world_is_alive  # the router's own look

    conf = json.dumps({"mode": "client", "connect": {"endpoints": [endpoint]},
                       "scouting": {"multicast": {"enabled": False}}})
    with zenoh.open(zenoh.Config.from_json5(conf)) as session:
        wait_for(lambda: _a_world_is_alive(session), TOKEN_SEEN, "the router to know the world's token")


def start_router(tmp_path: Path, endpoint: str) -> subprocess.Popen:
    with open(tmp_path / "router.log", "wb") as log:
        router = subprocess.Popen(swarm_cmd("router", "-l", endpoint), stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True)
    wait_for(lambda: b'"router"' in (tmp_path / "router.log").read_bytes(), STARTED, "the router's id")
    return router


def test_an_orphaned_router_stops_after_a_second_with_no_world_not_at_one_look_that_missed_it() -> None:
    """One liveliness query that came back empty (its 0.5 s timeout, on a loaded machine) stopped an orphaned
    router while its world still ended the tick in hand; a world seen again starts the count over."""
    from swarm.processes import WORLD_ABSENT_FOR, Absence

    world = Absence(WORLD_ABSENT_FOR)
    assert not world.gone(True, 100.0)
    assert not world.gone(False, 100.1)  # one look missed it
    assert not world.gone(False, 100.1 + WORLD_ABSENT_FOR - 0.01)
    assert not world.gone(True, 101.2)  # seen again
    assert not world.gone(False, 101.3)
    assert world.gone(False, 101.3 + WORLD_ABSENT_FOR)


def test_a_router_whose_launcher_died_serves_until_the_world_is_gone(tmp_path: Path) -> None:
    """The world and its robots still need the router to end the tick in hand (PARENT_GONE, its parent-death
    signal under `swarm run`): it serves on while a world's token is alive, and stops once none is, not after
    the whole grace (the port of a fixed -l was still taken then, and a resume was refused)."""
    from procs import free_port

    from swarm.processes import ORPHAN_GRACE
    from swarm.supervisor import PARENT_GONE

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(tmp_path, endpoint)
    world = subprocess.Popen([sys.executable, "-c", WORLD_TOKEN % endpoint], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, start_new_session=True)
    alone: subprocess.Popen | None = None
    try:
        assert world.stdout is not None and world.stdout.readline().strip() == "ready"
        wait_for_world_token(endpoint)
        router.send_signal(PARENT_GONE)
        time.sleep(HELD)
        assert router.poll() is None, "the router left while a world was there"
        assert world.stdin is not None
        world.stdin.close()  # the world exits, and its token goes with its session
        gone = time.monotonic()
        assert router.wait(STOPPED) == 0
        assert time.monotonic() - gone < ORPHAN_GRACE - HELD, "it waited for its grace, not for the world"
        alone = start_router(tmp_path, endpoint)  # the port is free again; with no world it stops at once
        sent = time.monotonic()
        alone.send_signal(PARENT_GONE)
        assert alone.wait(STOPPED) == 0 and time.monotonic() - sent < ORPHAN_GRACE - HELD
    finally:
        for proc in (router, world, alone):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)


@pytest.mark.parametrize("sig,status,says", [
    (signal.SIGTERM, 130, "every robot of this run left, each with status 0: stopped from outside this run"),
    (signal.SIGKILL, 1, "every robot of this run is gone for good, 2 of them failed: r00 (status -9), r01 (status -9)"),
])
def test_a_run_whose_robots_are_all_gone_for_good_ends_instead_of_holding_its_clock(tmp_path: Path, sig: signal.Signals,
                                                                                    status: int, says: str) -> None:
    """No restart is coming (SIGTERM is a clean exit; --restart never): the world would hold its clock
    for a robot to come back, forever. The run ends in one line: interrupted, or failed."""
    out = tmp_path / "run"
    with running("run", "--robots", "2", "--steps", "1000000", "--restart", "never", "--out", str(out), "--quiet",
                 log=tmp_path / "run.log") as proc:
        pids = wait_for(lambda: read_json(out / "processes.json"), STARTED, "processes.json")["pids"]
        wait_for(lambda: ticks_done(out) >= 100, TICKING, "100 ticks")
        for rid in ("r00", "r01"):
            os.kill(pids[rid], sig)
        assert proc.wait(RUN) == status
    log = (tmp_path / "run.log").read_text()
    assert says in log and "Traceback" not in log
    summary = json.loads((out / "summary.json").read_text())  # merged, failed or not: the restart record too
    assert summary["interrupted"] and "supervision" in summary and summary["robot_exit_codes"]
