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


@pytest.mark.parametrize("command", ["run", "world", "chaos"])
def test_a_deadline_beside_a_tick_rate_is_refused(tmp_path: Path, command: str) -> None:
    """--deadline is lockstep's; in real time it was ignored without a word. `swarm chaos` passes its swarm's
    flags (after --) to the same check."""
    pace = ["--tick-hz", "20", "--deadline", "1"]
    args = ["chaos", "--duration", "5", "--out", str(tmp_path / "chaos"), "--", *pace] if command == "chaos" \
        else [command, *pace, "--out", str(tmp_path / "run")]
    said = one_line_refusal(swarm(*args))
    assert "--deadline is lockstep's wait for a tick's acts; in real time (--tick-hz)" in said
    assert not (tmp_path / "run").exists() and not (tmp_path / "chaos").exists()


@pytest.mark.parametrize("part", ["world", "robots"])
def test_chaos_of_one_part_of_a_swarm_is_refused(tmp_path: Path, part: str) -> None:
    """`swarm chaos -- --only world` started a world alone and waited 120 s for robots that never came."""
    said = one_line_refusal(swarm("chaos", "--duration", "5", "--out", str(tmp_path / "chaos"), "--", "--only", part,
                                  "-e", "tcp/127.0.0.1:7447"))
    assert f"--only {part}: swarm chaos runs a whole swarm on this host" in said
    assert not (tmp_path / "chaos").exists()


def test_a_watch_of_a_run_that_dials_by_its_own_config_says_to_give_that_config(tmp_path: Path) -> None:
    """A run whose processes dial what its -c FILE names keeps no endpoint in its processes file: `swarm watch
    --run DIR` waited 20 s and then said there was no processes.json there, beside the file."""
    import json

    (tmp_path / "processes.json").write_text(json.dumps({"endpoint": None, "swarm": "site", "pids": {}}))
    said = one_line_refusal(swarm("watch", "--run", str(tmp_path), "--seconds", "5"))
    assert "its processes dial what the run's own -c FILE (or --cfg) names" in said and "--swarm site" in said


def test_a_peer_world_part_given_an_endpoint_to_dial_is_refused(tmp_path: Path) -> None:
    """`swarm run --only world -e X` in peer mode dropped the -e without a word: the world never dialled X."""
    said = one_line_refusal(swarm("run", "--only", "world", "-e", "tcp/127.0.0.1:7447", "--out", str(tmp_path / "w")))
    assert "--only world: -e is where robots connect, and they connect to this world" in said
    assert not (tmp_path / "w").exists()
