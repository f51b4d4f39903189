"""`swarm chaos`'s checks fail on the faults they are there to catch (an audit made each fault happen in a real
run; here each is written as the files such a run leaves, without a swarm)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm.chaos import ChaosRun
from swarm.chaos_schedule import ScheduleError, make_schedule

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


def _births(robot: int, ticks: list[int]) -> list[tuple[int, int, int, str, str]]:
    return [(t, robot, g, f"r{robot}.{g - 1}", f"r{robot}.{g - 1}") for g, t in enumerate(ticks, start=1)]


def _kill(t: float, target: str, births: int, last_tick: int | None = None) -> dict[str, Any]:
    last = None if last_tick is None else [last_tick, births]
    return {"event": "kill-robot", "target": target, "t": t,
            "saved": {"genome_sha256": "x", "generation": births, "births": births, "last_birth": last}}


def test_a_lineage_lost_at_a_kill_fails_lineage_unbroken(tmp_path: Path) -> None:
    """A real run whose r03 lost a births.log line between its kill and its restart: r03 started afresh, its 11
    births before the kill gone from robot.json and lineage.csv, and lineage_unbroken passed (its fresh lineage
    runs 1, 2, 3... too). Every birth a killed robot had saved is in the run's lineage at the end."""
    # r02 had 4 births, the last at tick 140, when it was killed; afresh, it was born 5 times after
    lineage = _births(0, [10, 20, 30]) + _births(1, [15, 25]) + _births(2, [160, 170, 180, 190, 200])
    _write_run(tmp_path, _joins(ROBOTS), lineage=lineage)
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log(_kill(150.0, "r02", 4, last_tick=140))
    report = run.check(dict.fromkeys([*ROBOTS, "world"], 0.1), 130)
    assert report["births_checked"] == 10
    assert report["lineage_problems"] == {"r02": ["its generation 4 of tick 140, saved before it was killed, is "
                                                  "not in lineage.csv"]}
    assert report["ok"]["lineage_unbroken"] is False
    run.log = _log(_kill(150.0, "r02", 6))  # and fewer births than it had saved
    assert run.check({}, 130)["lineage_problems"]["r02"] == ["6 births saved before it was killed, 5 in lineage.csv"]


def test_a_killed_robot_that_carried_its_lineage_on_passes(tmp_path: Path) -> None:
    _write_run(tmp_path, _joins(ROBOTS), lineage=_births(2, [100, 140, 160]))
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log(_kill(150.0, "r02", 2, last_tick=140))
    report = run.check({}, 130)
    assert report["lineage_problems"] == {} and report["ok"]["lineage_unbroken"] is True


def test_a_robot_killed_before_the_world_is_back_is_not_held_to_its_saved_births() -> None:
    """A robot killed while the world was down (or waiting for its robots) goes back with it to its checkpoint,
    and lives the births after it again, differently in a run that is not its seed's: lineage_unbroken held it to
    them from the world's kill on. It is held once the world has taken its robots in again, and a margin."""
    from swarm.chaos_verdicts import WORLD_BACK_MARGIN, kept_births

    world_kill = {"event": "kill-world", "target": "world", "t": 60.0}
    joins = [{"robot": r, "joined": True, "t": t} for r, t in (("r00", 30.0), ("r00", 63.0), ("r01", 64.0),
                                                               ("r00", 80.0))]  # r00's 80.0: a later return
    back = 64.0 + WORLD_BACK_MARGIN
    log = [world_kill, _kill(62.0, "r00", 4), _kill(back - 0.5, "r01", 3), _kill(back + 1.0, "r02", 5)]
    assert sorted(kept_births(log, joins)) == ["r02"]  # r00 killed while the world was down, r01 as it came back
    assert sorted(kept_births([_kill(62.0, "r00", 4)], joins)) == ["r00"]  # no world kill: every kill counts
    assert kept_births([world_kill, _kill(70.0, "r00", 4)], []) == {}  # the world never back: none


def test_the_kill_records_the_last_birth_its_robot_saved(tmp_path: Path, clean: Any) -> None:
    from swarm.births_log import BirthsLog
    from swarm.brain import Body, Brains
    from swarm.chaos_facts import last_birth
    from swarm.lineage import Birth
    from swarm.params import BrainParams

    bank = Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1)
    births = [Birth(t, 0, g, (f"r0.{g - 1}", f"r0.{g - 1}")) for g, t in enumerate([30, 70, 90], start=1)]
    log = BirthsLog(tmp_path)
    state = {**bank.state(lineage=False), "lineage": log.mark(births)}
    log.close()
    assert last_birth(tmp_path, state) == [90, 3]
    (tmp_path / "births.log").unlink()
    assert last_birth(tmp_path, state) is None


def test_a_hole_in_the_runs_lineage_csv_fails_lineage_unbroken(tmp_path: Path) -> None:
    """The check read each robot's robot.json, not the lineage the run hands over: a lineage.csv that lost a row
    (its generation 2) passed."""
    lineage = _births(0, [10, 20, 30])
    del lineage[1]
    _write_run(tmp_path, _joins(ROBOTS), lineage=lineage)
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log()
    report = run.check({}, 130)
    assert report["lineage_problems"] == {"r00": ["birth 2 has generation 3"]}
    assert report["ok"]["lineage_unbroken"] is False


def test_births_a_world_kill_took_back_are_no_loss(tmp_path: Path) -> None:
    """A robot killed before a world kill may return, with the world, to a checkpoint before some of its saved
    births: those are lived again, or not yet when the harness stops the run. Only kills after the last world
    kill are held to their saved births."""
    _write_run(tmp_path, _joins(ROBOTS), {"final_tick": 900, "ticks_run": 300, "world_resumes": 1},
               lineage=_births(1, [15, 25]))
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log(_kill(150.0, "r01", 3), _kill_world(151.0, 600))
    report = run.check({}, 130)
    assert report["lineage_problems"] == {} and report["ok"]["lineage_unbroken"] is True


FAKE_SWARM = """
import json, os, signal, sys, time
out = sys.argv[sys.argv.index("--out") + 1]
signal.signal(signal.SIGTERM, lambda *_: sys.exit(130))
open(os.path.join(out, "metrics.csv"), "w").write("tick\\n")
json.dump({"pids": {"world": os.getpid()}}, open(os.path.join(out, "processes.json"), "w"))
while True:
    time.sleep(0.1)
"""

SLOW_CHECKS = """
import sys, time
import swarm.chaos
from swarm.cli import main

class SlowChecks(swarm.chaos.ChaosRun):  # its swarm a stand-in (one 'world' that exits on SIGTERM)
    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.command = [sys.executable, "-c", FAKE, "swarm.cli", "--out", str(self.out)]

    def check(self, *args):
        (self.out / "checking").touch()
        time.sleep(60)  # s: far longer than the test waits; the signal lands in here
        return super().check(*args)

swarm.chaos.ChaosRun = SlowChecks
sys.exit(main(["chaos", "--duration", "1", "--kill-every", "0", "--back-within", "0.5", "--out", OUT, "--",
               "--robots", "3"]))
"""


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])
def test_a_stop_while_the_harness_checks_is_one_line_and_its_status(tmp_path: Path, sig: str) -> None:
    """The stop handlers covered the faults and the swarm's stop, not the checks after them: a SIGTERM or SIGHUP
    then killed the harness outright, with no line and no status of its own (-15)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "chaos"
    code = f"FAKE = {FAKE_SWARM!r}\nOUT = {str(out)!r}\n{SLOW_CHECKS}"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)})
    try:
        for _ in range(600):  # 60 s at most for the harness to start, run 1 s of no faults and stop its stand-in
            if (out / "checking").exists() or proc.poll() is not None:
                break
            time.sleep(0.1)
        assert (out / "checking").exists(), proc.communicate(timeout=10)
        proc.send_signal(getattr(signal, sig))
        _, err = proc.communicate(timeout=20)  # s: the harness has nothing left to stop; it ends at once
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 128 + getattr(signal, sig), (proc.returncode, err)
    assert err.strip().splitlines() == [f"swarm: stopped by {sig}"], err


def test_a_schedule_of_absurd_size_is_refused_before_it_is_drawn() -> None:
    """`--duration 1e300` (or a --kill-every of a microsecond) drew faults for ever, its memory growing, with no
    word: at 1e300 s, t += 10 no longer moves t."""
    with pytest.raises(ScheduleError, match="faults"):
        make_schedule(1, 1e300, ROBOTS, kill_every=10.0)
    with pytest.raises(ScheduleError, match="faults"):
        make_schedule(1, 120.0, ROBOTS, pause_every=1e-6)
    assert len(make_schedule(1, 120.0, ROBOTS, kill_every=10.0)) == 11


def test_no_robot_is_paused_twice_at_once() -> None:
    """Pauses longer than their period overlap, and two of them could fall on one robot: that is no second pause.
    Its SIGSTOP found the robot stopped already, the first pause's SIGCONT woke it in the middle of the second,
    and the checks paired both with that SIGCONT (the second's 15 s judged as the 5 s up to it). A pause goes to a
    robot not paused then, while there is one."""
    schedule = make_schedule(3, 300.0, ["r00", "r01"], pause_every=10.0, pause_seconds=15.0)
    pauses = [f for f in schedule if f.kind == "pause-robot"]
    assert len(pauses) == 28  # at 10, 20... 280 s: the one of 290 s could outlast the 300 s
    for a in pauses:
        assert not [b for b in pauses if b is not a and b.target == a.target and a.at <= b.at < a.at + a.seconds]


def test_pauses_that_never_overlap_are_drawn_as_before() -> None:
    """The seed's schedule is unchanged where no two pauses overlap (the README's soak, seed 1)."""
    robots = [f"r{i:02d}" for i in range(20)]
    pauses = [(f.at, f.target) for f in make_schedule(1, 120.0, robots, kill_every=10.0, pause_every=40.0,
                                                      kill_world_at=(65.0,)) if f.kind == "pause-robot"]
    assert pauses == [(41.976, "r12"), (81.866, "r00")]  # drawn by the code before this change


def test_a_pause_that_would_outlast_the_duration_is_refused() -> None:
    """`--duration 40 --pause-every 20 --pause-seconds 1e9` was carried out: the harness waited for the pause's end,
    its robot SIGSTOPped for 30 years. A pause is drawn only where it ends within --duration, whatever its draw (up
    to 3 s late), and a schedule where none does is refused, as a world kill past the duration is."""
    with pytest.raises(ScheduleError, match="--pause-seconds 1e"):
        make_schedule(1, 40.0, ROBOTS, pause_every=20.0, pause_seconds=1e9)
    with pytest.raises(ScheduleError, match="58 s"):  # the pause drawn after 40 s ends by 40 + 3 + 15
        make_schedule(1, 50.0, ROBOTS, pause_every=40.0, pause_seconds=15.0)
    assert len(make_schedule(1, 58.0, ROBOTS, pause_every=40.0, pause_seconds=15.0)) == 1


STUCK_SWARM = """
import json, os, signal, subprocess, sys, time
out = sys.argv[sys.argv.index("--out") + 1]
signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a swarm run that does not exit once its processes are gone
world = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_DFL); "
                          "time.sleep(600)", "swarm.cli", "--out", out])  # SIG_IGN outlives exec: undone
open(os.path.join(out, "metrics.csv"), "w").write("tick\\n")
json.dump({"pids": {"world": world.pid}}, open(os.path.join(out, "processes.json"), "w"))
world.wait()
while True:
    time.sleep(0.1)
"""


def test_a_swarm_run_that_does_not_exit_after_its_processes_fails_the_checks_without_a_traceback(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The harness waited 60 s for `swarm run` to exit once its world and robots were gone, and then ended in a
    TimeoutExpired traceback, with no report. Now it says so, kills it, and its checks fail on its status."""
    import sys

    import swarm.chaos

    monkeypatch.setattr(swarm.chaos, "SWARM_EXIT_WAIT", 1.0)  # s: the stand-in never exits; no need for 60
    out = tmp_path / "chaos"
    run = ChaosRun(out, [], [], back_within=0.0, robots=[],
                   command=[sys.executable, "-c", STUCK_SWARM, "swarm.cli", "--out", str(out)])
    report = run.run(0.5)
    assert any(e["event"] == "swarm run did not exit" for e in run.log)
    assert report["swarm_status"] == -9 and report["ok"]["completed"] is False
    assert json.loads((out / "chaos_report.json").read_text())["swarm_status"] == -9


def test_a_damaged_jsonl_or_lineage_file_loses_only_its_damaged_lines(tmp_path: Path) -> None:
    """membership.jsonl with bytes that are not UTF-8 (or a line that is JSON but no row) was a traceback of chaos's
    checks (UnicodeDecodeError, then 'int' object has no attribute 'get'), not a verdict."""
    from swarm.chaos_facts import read_jsonl, read_lineage

    path = tmp_path / "membership.jsonl"
    path.write_bytes(b'{"robot": "r00", "joined": true}\n{"robot": "r\xfa1"\n3\n{"robot": "r02", "joined": true}\n')
    assert [row["robot"] for row in read_jsonl(path)] == ["r00", "r02"]
    (tmp_path / "lineage.csv").write_bytes(b"tick,robot,generation,parent_a,parent_b\n"
                                           b"5,1,1,r00,r02\n\xfa7,1,2,r01,r00\n")
    assert read_lineage(tmp_path) == {1: [(5, 1, "r00")]}  # the damaged row is left out: r01's line breaks there
