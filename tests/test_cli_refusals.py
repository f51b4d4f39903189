"""Flags a node process (swarm world, swarm robot) refuses in one line, exit 2, before it joins anything."""

import subprocess
import sys
from pathlib import Path

import pytest

from swarm.endpoints import free_port


def swarm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "swarm.cli", *args], capture_output=True, text=True, timeout=60)


def one_line_refusal(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    return r.stderr


@pytest.mark.parametrize("node", [["world"], ["robot", "--id", "r01"]], ids=["world", "robot"])
def test_log_every_beside_run_config_is_refused(tmp_path: Path, node: list[str]) -> None:
    """The run's config gives its status interval; a flag beside it would be quietly overridden."""
    config = tmp_path / "config.json"
    config.write_text("{}")  # not read: the flags are refused first (else: "is not a run's config.json")
    said = one_line_refusal(swarm(*node, "--run-config", str(config), "--log-every", "5"))
    assert f"--run-config {config} gives the run: leave out --log-every" in said


def test_a_robot_id_outside_the_swarm_is_refused() -> None:
    # r05 is the sixth robot: a swarm of 5 is r00..r04. Should the check let it by, the robot dials a port
    # nobody listens on and gives up after --world-timeout 1 s (status 3), so the test fails fast, not hangs
    r = swarm("robot", "--id", "r05", "--robots", "5", "-e", f"tcp/127.0.0.1:{free_port()}", "--world-timeout", "1")
    assert "robot r05 is outside a swarm of 5 robots" in one_line_refusal(r)


@pytest.mark.parametrize("value, said", [("0", "0 must be above 0"), ("-5", "-5 must be above 0"),
                                         ("nan", "'nan' is not a finite number"), ("inf", "'inf' is not a finite"),
                                         ("1e9", "1e9 is above 1000 ticks a second")])
def test_a_tick_rate_no_world_can_keep_is_refused(tmp_path: Path, value: str, said: str) -> None:
    """--tick-hz 1e9 ran: the world ticked as fast as it could (1878 ticks/s) and 99.5% of the acts missed their
    tick, with nothing said. Refused before anything starts, beside --deadline as alone."""
    r = swarm("run", "--robots", "2", "--steps", "5", "--tick-hz", value, "--deadline", "1", "--out",
              str(tmp_path / "run"))
    assert said in one_line_refusal(r)
    assert not (tmp_path / "run").exists()
