"""Crashes over real processes, each with its own Zenoh session: a world SIGKILLed mid-run, and a whole
swarm frozen and killed at once (a power loss: nobody saves on the way out). A restarted world
replays from its last checkpoint, and each robot returns to the state it kept at that checkpoint
(Sense.checkpoint), so both runs end with the trace, lineage and metrics of `swarm sim`."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from procs import read_json, running, swarm_cmd, ticks_done, wait_for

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
