"""How a robots part (`swarm run --only robots`, one host of a swarm over several) ends: status 0 only when its
robots left on the world's end; a part whose robots all failed says why in one line."""

import subprocess
from pathlib import Path

import pytest
from procs import free_port, running, swarm_cmd

from swarm.robot_service import RUN_MISMATCH, WORLD_LOST
from swarm.run_end import robots_part_status

PART_TIMEOUT = 120  # s: the robots find the world's run id within a second or two of their session opening


def test_robots_that_find_the_world_running_another_run_fail_their_part_with_status_2(tmp_path: Path) -> None:
    """A flag that differs between the parts (here the seed) is a user mistake: not status 0, as it was."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--robots", "2", "--steps", "500", "--quiet"]
    with running("run", "--only", "world", *common, "--seed", "1", "--out", str(tmp_path / "w"), "-l", endpoint,
                 log=tmp_path / "world.log"):
        r = subprocess.run(swarm_cmd("run", "--only", "robots", *common, "--seed", "2", "--out", str(tmp_path / "r"),
                                     "-e", endpoint), capture_output=True, text=True, timeout=PART_TIMEOUT)
    assert r.returncode == 2, r.stdout + r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("swarm: error:")]
    assert len(errors) == 1 and "2 of 2 robots of this part failed" in errors[0]
    assert "the world runs another run" in errors[0] and "Traceback" not in r.stderr


def test_the_status_of_a_robots_part_from_its_robots_exit_codes(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert robots_part_status({"r00": 0, "r01": 0}, tmp_path) == 0
    assert capsys.readouterr().err == ""
    assert robots_part_status({"r00": WORLD_LOST, "r01": WORLD_LOST}, tmp_path) == 1
    assert "found no world within --world-timeout" in capsys.readouterr().err
    assert robots_part_status({"r00": 0, "r01": -9}, tmp_path) == 1
    err = capsys.readouterr().err
    assert "1 of 2 robots of this part failed: r01 (status -9)" in err and str(tmp_path / "logs") in err
    assert robots_part_status({"r00": RUN_MISMATCH, "r01": 1}, tmp_path) == 1  # not only a mistake of flags
