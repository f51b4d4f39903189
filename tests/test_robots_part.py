"""How a robots part (`swarm run --only robots`, one host of a swarm over several) ends: status 0 only when its
robots left on the world's end; a part whose robots all failed says why in one line."""

import json
import subprocess
from pathlib import Path

import pytest
from procs import free_port, read_json, running, swarm_cmd, wait_for

from swarm.robot_service import RUN_MISMATCH, WORLD_LOST
from swarm.run_end import robots_part_status

PART_TIMEOUT = 120  # s: the robots find the world's run id within a second or two of their session opening
# s for a 2-robot, 300-tick lockstep run's parts to end: it takes about 5 s here; a robot that never finds its world
# waits its --world-timeout (30 s) and is restarted, so a part that has not ended by then is not finding it
RUN_WITHIN = 60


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


def test_what_differs_between_two_runs_configs_is_named_by_key() -> None:
    from swarm.params import BrainParams
    from swarm.runconfig import RunSpec, run_differences
    from worldsim.scenario import load_scenario

    clean = load_scenario("clean")
    mine = RunSpec(clean, BrainParams(), 1, 500).to_config("distributed")
    assert run_differences(mine, mine) == []
    theirs = RunSpec(clean.with_overrides(robots=3), BrainParams().with_overrides(max_age=300), 2, 500)
    found = run_differences(mine, theirs.to_config("distributed"))
    assert found[0] == "seed: 1 here, 2 there" and "scenario.robots: 20 here, 3 there" in found
    assert any(item.startswith("brain.max_age: ") for item in found) and len(found) <= 5
    assert run_differences(mine, "not a config") == [] and run_differences(mine, {}) == []


def test_a_robots_part_without_e_dials_the_world_its_config_file_names(tmp_path: Path) -> None:
    """docs/deploy.md: the world's endpoint goes into the -c file's connect/endpoints, and every process loads
    that file. A robots part given it and no -e handed each robot `--connect tcp/127.0.0.1:<a port of its own>`,
    which replaced the file's endpoints: its robots never saw the world (status 3, restarted, for ever)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tmp_path / "zenoh.json5"
    config.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [endpoint]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    common = ["--robots", "2", "--steps", "300", "--seed", "1", "--quiet"]
    with running("run", "--only", "world", *common, "--out", str(tmp_path / "w"), "-l", endpoint,
                 log=tmp_path / "world.log") as world, \
            running("run", "--only", "robots", *common, "--out", str(tmp_path / "r"), "-c", str(config),
                    log=tmp_path / "robots.log") as robots:
        wait_for(lambda: world.poll() is not None and robots.poll() is not None, RUN_WITHIN, "both parts to end")
    assert robots.returncode == 0, (tmp_path / "robots.log").read_text()
    assert world.returncode == 0, (tmp_path / "world.log").read_text()
    assert read_json(tmp_path / "w" / "summary.json")["ticks_run"] == 300
    assert read_json(tmp_path / "r" / "processes-robots-r00-r01.json")["endpoint"] is None  # no loopback guess


# a lease of 2 s: each refusal waits a lease and a second for the other's token to go (3 s), not 11
LEASE = ["--lease-ms", "2000"]
# s for a part to end beside a world or robot of its swarm: its processes start (a few s), wait 3 s and refuse;
# restarted, as they were, such a part had not ended after 100 s
REFUSED_WITHIN = 60


def test_a_part_beside_a_running_world_or_robot_of_its_swarm_ends_in_one_line(tmp_path: Path) -> None:
    """A second world part of a swarm, or a robots part whose ids run elsewhere: each of its processes refused (in
    its own log), was restarted, and refused again, every 12-14 s for ever at the default lease, with nothing on
    the part's terminal. Their refusal has its own status now (6, IN_USE), which swarm run does not restart."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    common = ["--robots", "2", "--steps", "100000", "--seed", "1", "--quiet", *LEASE]
    with running("world", *common, "--out", str(tmp_path / "w"), "-l", endpoint, log=tmp_path / "world.log"), \
            running("robot", "--id", "r00", *common, "-e", endpoint, log=tmp_path / "r00.log"):
        second = subprocess.run(swarm_cmd("run", "--only", "world", *common, "--out", str(tmp_path / "w2"),
                                          "--cfg", f'connect/endpoints:["{endpoint}"]'),
                                capture_output=True, text=True, timeout=REFUSED_WITHIN)
        robots = subprocess.run(swarm_cmd("run", "--only", "robots", "--ids", "r00", *common, "--out",
                                          str(tmp_path / "r"), "-e", endpoint),
                                capture_output=True, text=True, timeout=REFUSED_WITHIN)
    errors = [line for line in second.stderr.splitlines() if line.startswith("swarm: error:")]
    assert second.returncode == 6 and len(errors) == 1, second.stderr
    assert "another world of swarm 'default'" in errors[0] and "Traceback" not in second.stderr
    errors = [line for line in robots.stderr.splitlines() if line.startswith("swarm: error:")]
    assert robots.returncode == 2 and len(errors) == 1, robots.stderr
    assert "r00 (status 6)" in errors[0] and "another process runs as each of them" in errors[0]
    assert "restart" not in (tmp_path / "r" / "logs" / "r00.log").read_text()  # refused once, not tried again
