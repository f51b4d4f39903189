"""How a supervised run part ends (swarm.run_end) over real child processes: a world done, one hung after its
results, and robots all gone while the world holds its clock."""

import os
import sys
import time
from pathlib import Path

import pytest

from swarm import run_end
from swarm.supervisor import Supervisor
from swarm.world_files import DONE


def test_a_world_that_wrote_its_results_but_does_not_exit_is_stopped_and_the_run_goes_on(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Seen at 100 robot processes whose mesh never formed: the world wrote summary.json and its DONE
    file, then hung for minutes in its Zenoh session's close, and `swarm run` waited for it."""

    monkeypatch.setattr(run_end, "WORLD_EXIT_GRACE", 1.0)  # s: the real grace is 15
    hangs = ("import pathlib, signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
             "pathlib.Path(sys.argv[1]).write_text('{}'); time.sleep(20)")  # 20 s: without the grace, it fails
    leaves = "import pathlib, sys; pathlib.Path(sys.argv[1]).write_text('{}')"
    for script, hung in ((hangs, True), (leaves, False)):
        (tmp_path / DONE).unlink(missing_ok=True)
        sup = Supervisor(tmp_path / "logs")
        world = sup.spawn("world", [sys.executable, "-c", script, str(tmp_path / DONE)])
        began = time.monotonic()
        ended = run_end.supervise_until_done(sup, world, [], tmp_path, None, None, time.time())
        assert ended == (run_end.WORLD_HUNG if hung else run_end.WORLD_DONE)
        # the grace, then SIGTERM (ignored) and SIGKILL after GRACE_SECONDS, and a start-up to spare
        assert world.proc.poll() is not None and time.monotonic() - began < 1.0 + 3.0 + 3.0


def test_robots_gone_while_the_world_writes_its_results_is_waited_for_not_stopped(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Robots leave on the world's `end`, which it puts after its results: a world that wrote summary.json is on
    its way out, not holding its clock for robots that will never come back; so too when the launcher comes to
    supervise only after that (a loaded machine: CI once saw it). An older run's summary.json is not this one's."""

    monkeypatch.setattr(run_end, "ROBOTS_GONE_GRACE", 0.3)  # s: the real grace is 10; the world below takes 2
    results = "import pathlib, sys, time; pathlib.Path(sys.argv[1]).write_text('{}'); time.sleep(2)"
    holds = "import time; time.sleep(30)"  # 30 s: only ROBOTS_GONE ends this one in time
    # a robot leaves once the world's results are there (on its `end`), or after 3 s of a world without them
    leaves_on_the_end = ("import os, sys, time; t = time.time() + 3\n"
                         "while not os.path.exists(sys.argv[1]) and time.time() < t: time.sleep(0.01)")
    summary = tmp_path / "summary.json"
    # (the world, an older run's summary.json there, the launcher late: its robot gone already, what it ends in)
    for script, stale, late, expected in ((results, False, False, run_end.WORLD_DONE),
                                          (results, False, True, run_end.WORLD_DONE),
                                          (holds, False, False, run_end.ROBOTS_GONE),
                                          (holds, True, False, run_end.ROBOTS_GONE)):
        summary.unlink(missing_ok=True)
        if stale:
            summary.write_text("{}")
            os.utime(summary, (time.time() - 3600,) * 2)  # an hour old: a run before this one
        sup = Supervisor(tmp_path / "logs")
        try:
            began = time.time()
            world = sup.spawn("world", [sys.executable, "-c", script, str(summary)])
            robot = sup.spawn("r00", [sys.executable, "-c", leaves_on_the_end, str(summary)])
            if late:
                robot.proc.wait(timeout=10)  # s: it leaves once the world (a Python start-up) wrote its results
            assert run_end.supervise_until_done(sup, world, [robot], tmp_path, None, None, began) == expected
        finally:
            sup.stop_all()
