import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from procs import folder_holder

SUMMARY_KEYS = {
    "scenario", "seed", "robots", "steps", "cells", "initial_dirt_per_cell", "steady_dirt_per_cell",
    "revisit_interval", "never_cleaned_fraction", "revisit_limit", "steps_to_stable", "species",
    "species_sizes", "steps_per_second", "trace_sha256",
}


def swarm(*args: str, timeout: float = 300, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "swarm.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd)


def test_sim_writes_the_whole_output_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = swarm("sim", "--steps", "300", "--seed", "5", "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    for name in ["config.json", "metrics.csv", "summary.json", "trace.npy", "dirt.png", "arena_start.png",
                 "arena_end.png", "lineage.csv", "genomes_end.npz"]:
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["cells"] == 1584 and summary["robots"] == 20 and summary["seed"] == 5
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 5 and config["version"] and config["brain"]["policy"] == "evolve"
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("tick,total_dirt,dirt_per_cell") and len(rows) == 1 + 3
    assert r.stdout.count("\n") <= 3  # --quiet: a summary line, no progress bar


def test_same_seed_gives_the_same_hash_through_the_cli(tmp_path: Path) -> None:
    hashes = []
    for name in ["a", "b"]:
        r = swarm("sim", "--steps", "200", "--seed", "8", "--out", str(tmp_path / name), "--quiet",
                  "--policy", "random")
        assert r.returncode == 0, r.stderr
        hashes.append(json.loads((tmp_path / name / "summary.json").read_text())["trace_sha256"])
    assert hashes[0] == hashes[1]


def test_report_redraws_the_plots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert swarm("sim", "--steps", "100", "--out", str(out), "--quiet").returncode == 0
    (out / "dirt.png").unlink()
    r = swarm("report", str(out))
    assert r.returncode == 0 and (out / "dirt.png").exists()


@pytest.mark.parametrize("args,message", [
    (["sim", "--scenario", "nowhere"], "unknown scenario"),
    (["sim", "--steps", "0"], "must be at least 1"),
    (["sim", "--param", "no_such=1"], "unknown brain parameters"),
    (["sim", "--param", "max_age=-5"], "maturity_age < max_age (maturity_age=100, max_age=-5)"),
    (["sim", "--param", "mutation_rate=2"], "mutation_rate is a probability, from 0 to 1 (mutation_rate=2"),
    (["sim", "--param", "memory_max=1"], "memory_max must be at least 2 (memory_max=1)"),
    (["sim", "--robots", "5000"], "do not fit"),
    (["report", "/nonexistent/folder"], "is not a folder"),
    (["sim", "--scenario", "BAD_TYPE_TOML"], "must be an integer"),
    (["sim", "--scenario", "BAD_KEY_TOML"], "unknown scenario keys"),
    (["run", "--deadline", "-1"], "--deadline: -1 must be above 0"),
    (["run", "--deadline", "inf"], "not a finite number"),
    (["run", "--tick-hz", "0"], "--tick-hz: 0 must be above 0"),
    (["run", "--tick-hz", "nan"], "not a finite number"),
    (["run", "--lease-ms", "-3"], "--lease-ms: -3 must be at least 1"),
    (["run", "--restart-window", "x"], "'x' is not a number"),
    (["world", "--observe-every", "0"], "--observe-every: 0 must be at least 1"),
    (["world", "--checkpoint-every", "-1"], "must be 0 or more"),
    (["robot", "--id", "r00", "--persist-every", "-1"], "--persist-every: -1 must be 0 or more"),
    (["robot", "--id", "r00", "--query-timeout", "0"], "must be above 0"),
    (["chaos", "--kill-every", "-2"], "--kill-every: -2 must be 0 or more"),
    (["watch", "--interval", "0"], "--interval: 0 must be above 0"),
    (["router", "--status-every", "-1"], "must be 0 or more"),
    (["run", "--swarm", "a/b"], "swarm name 'a/b' must be"),
    (["run", "-e", "garbage"], "no Zenoh protocol 'garbage'"),  # refused before any process starts
    (["run", "--robot-listen", "tcp/"], "bad endpoint 'tcp/'"),
    (["run", "--cfg", "transport/link/tx/lease:abc"], "--cfg 'transport/link/tx/lease:abc': expected"),
    (["chaos", "--kill-world-at", "5,nan"], "is not a list of seconds"),
    (["sim", "--out", "A_FILE"], "a file is in the way"),
    (["chaos", "--duration", "3", "--robots", "3"], "the flags of swarm run go after --"),
    (["chaos", "--", "--robots", "3", "--out", "x"], "--out goes before --"),
    (["sim", "--scenario", "missing.toml"], "no scenario file missing.toml"),
    (["sim", "--scenario", "NEG_TOML"], "arena -3x36 must be between"),
    (["world", "--run-config", "NOT_A_CONFIG"], "is not a run's config.json"),
    (["world", "--run-config", "TMP"], "cannot read it (Is a directory)"),  # said only 'Is a directory'
    (["world", "-c", "TMP"], "is not a file"),  # said the folder does not exist
    (["world", "--run-config", "NOT_A_CONFIG", "--robots", "7"], "gives the run: leave out --robots"),
    (["run", "--out", "A_FILE/sub"], "a file is in the way"),
    (["sim", "--policy", "random", "--param", "policy=evolve"], "disagree: give one"),
    (["watch", "--run", "TMP"], "no processes.json there"),
    (["watch", "--run", "DAMAGED_RUN"], "its processes.json names no endpoint (damaged?)"),  # said none was there
    (["run", "-l", "tcp/127.0.0.1:99999"], "the port must be a number from 0 to 65535"),  # Zenoh's check passes it
    (["run", "-l", "tcp/192.0.2.1:7447"], "cannot listen on tcp/192.0.2.1:7447"),  # not this host's address
    (["run", "-e", "tcp/foo"], "cannot connect to tcp/foo: give a host and a port"),  # Zenoh's check passes it
    (["run", "-e", "tcp/127.0.0.1:99999"], "a port from 1 to 65535"),
    (["run", "--only", "robots", "-e", "tcp/127.0.0.1:abc"], "cannot connect to tcp/127.0.0.1:abc"),
    (["run", "-e", "xyz/1.2.3.4:5"], "no Zenoh protocol 'xyz'"),  # else every robot fails to open a session
    (["router", "-e", "tcp/foo"], "cannot connect to tcp/foo"),
    (["run", "--mode", "client"], "give the router to connect to"),
    (["run", "--ids", "r00"], "use it with --only robots"),  # else the world waits its start timeout for r01..
    (["run", "--only", "robots"], "give the world part's endpoint with -e"),  # else they dial a random port
    (["router", "--mode", "client"], "swarm router runs as a router: drop --mode client"),
    (["run", "--router", "--mode", "peer"], "client of its router: drop --mode peer"),  # not 5 restarts of all
    # a note that the world part listens on loopback only came first, of a part that was then refused
    (["run", "--router", "--only", "world"], "with --only, start `swarm router`"),
    (["run", "--tls-dir", "TMP", "--robots", "3"], "ca.pem (and 8 more files)"),  # it left an empty run folder
    # swarm run's flags, unknown: it said '(see swarm --help)', which lists none of them
    (["chaos", "--duration", "3", "--", "--robts", "3"],
     "swarm run: error: unrecognized arguments after --: --robts 3 (see swarm run --help)"),
    (["merge", "/nonexistent/folder"], "/nonexistent/folder: no such folder"),
    (["merge", "A_FILE"], "a_file: not a folder (give the output folder"),  # said 'no such folder'
    (["bench", "--robots", "5,0"], "robots must be at least 1 (got 0)"),
    (["sim", "--param", "max_age=NaN"], "max_age must be a finite number, got nan"),  # was a traceback
    (["sim", "--param", "max_age=1e30"], "max_age must be at most 1,000,000,000"),  # was an OverflowError
    (["sim", "--param", "energy_cost=-Infinity"], "energy_cost must be a finite number"),  # ran
    (["sim", "--param", "energy_cost=-1"], "energy_cost must not be negative"),
    (["sim", "--param", "energy_max=null"], "null is no value"),  # was the default, quietly
    (["sim", "--rob", "3"], "swarm sim: error: unrecognized arguments: --rob 3"),  # the command's, not swarm's
    (["robot", "--id", "r0", "--robots", "5"], "--id r0: a robot of a swarm of 5 is r00"),  # ran as r00
    (["run", "--only", "robots", "--ids", "r00,r00-r01", "-e", "tcp/127.0.0.1:7447"], "r00 is given twice"),
    (["chaos", "--kill-world-at", "3,3"], "gives a time twice"),
    (["watch", "--run", "A_FILE"], "not a folder"),  # it waited 20 s for a processes.json
    (["router", "--mode", "peer"], "swarm router runs as a router: drop --mode peer"),  # said it was a router
    (["run", "--only", "robots", "--ids", "r00-r02", "-e", "tcp/127.0.0.1:7447", "--robot-listen",
      "tcp/127.0.0.1:7600"], "3 robots cannot listen on one port"),  # two of them restarted till given up
    (["run", "--only", "world", "-l", "tcp/127.0.0.1"], "cannot listen on tcp/127.0.0.1: give an address and a port"),
    (["world", "-l", "tcp/127.0.0.1"], "cannot listen on tcp/127.0.0.1: give an address"),  # Zenoh: no endpoint named
    (["router", "-l", "tcp/127.0.0.1"], "cannot listen on tcp/127.0.0.1: give an address"),
    (["robot", "--id", "r00", "-e", "tcp/127.0.0.1"], "cannot connect to tcp/127.0.0.1: give a host and a port"),
    (["watch", "--once", "-e", "tcp/127.0.0.1"], "cannot connect to tcp/127.0.0.1"),  # it waited 30 s
    # `--out "$OUT"` with OUT unset: the current folder, whose summary.json and metrics.csv the run wrote over
    (["sim", "--out", "", "--steps", "5"], "argument --out: an empty folder name"),
    (["sweep", "--out", " ", "--steps", "5"], "argument --out: an empty folder name"),
    (["report", ""], "argument folder: an empty folder name"),
])
def test_user_mistakes_get_one_clear_line_and_no_traceback(args: list[str], message: str, tmp_path: Path) -> None:
    (tmp_path / "bad_type.toml").write_text('width = "wide"\n')
    (tmp_path / "bad_key.toml").write_text("wdth = 40\n")
    (tmp_path / "a_file").write_text("")
    (tmp_path / "neg.toml").write_text("width = -3\n")
    (tmp_path / "summary.json").write_text('{"scenario": "clean", "seed": 1}')
    (tmp_path / "damaged").mkdir()
    (tmp_path / "damaged" / "processes.json").write_bytes(b"\xfa{\"endp")
    files = {"BAD_TYPE_TOML": str(tmp_path / "bad_type.toml"), "BAD_KEY_TOML": str(tmp_path / "bad_key.toml"),
             "A_FILE": str(tmp_path / "a_file"), "A_FILE/sub": str(tmp_path / "a_file" / "sub"), "TMP": str(tmp_path),
             "NEG_TOML": str(tmp_path / "neg.toml"), "NOT_A_CONFIG": str(tmp_path / "summary.json"),
             "DAMAGED_RUN": str(tmp_path / "damaged")}
    here = tmp_path / "cwd"  # a command's default --out is under runs/ here: a mistake must leave none of it
    here.mkdir()
    r = swarm(*[files.get(a, a) for a in args], cwd=here)
    assert r.returncode == 2
    assert message in r.stderr
    assert not (here / "runs").exists(), sorted(str(f) for f in (here / "runs").rglob("*"))
    assert r.stdout == "" or args[0] == "router", r.stdout  # nothing half-printed before the error (a table's header)
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr  # no usage block before it


def test_a_router_on_a_port_in_use_says_so_in_one_line() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        r = swarm("router", "-l", f"tcp/127.0.0.1:{port}", timeout=60)
    assert r.returncode == 2 and "Address already in use" in r.stderr and "Traceback" not in r.stderr


def test_param_sets_policy_and_affinity_when_their_flags_are_not_given(tmp_path: Path) -> None:
    # two-zones-adjacent runs with affinity by default, so affinity=false must be what turns it off
    r = swarm("sim", "--scenario", "two-zones-adjacent", "--steps", "50", "--robots", "3", "--param", "policy=random",
              "--param", "affinity=false", "--out", str(tmp_path / "run"), "--quiet")
    assert r.returncode == 0, r.stderr
    brain = json.loads((tmp_path / "run" / "config.json").read_text())["brain"]
    assert brain["policy"] == "random" and brain["affinity"] is False


def test_each_scenario_has_the_papers_affinity_by_default_and_the_flag_overrides_it(tmp_path: Path) -> None:
    """clean and two-zones-separate ran without affinity in the paper; the adjacent zones with it."""
    def affinity(*args: str) -> bool:
        out = tmp_path / str(len(list(tmp_path.iterdir())))
        r = swarm("sim", *args, "--steps", "20", "--robots", "3", "--out", str(out), "--quiet")
        assert r.returncode == 0, r.stderr
        return json.loads((out / "config.json").read_text())["brain"]["affinity"]

    assert affinity("--scenario", "clean") is False
    assert affinity("--scenario", "two-zones-separate") is False
    assert affinity("--scenario", "two-zones-adjacent") is True
    assert affinity("--scenario", "clean", "--affinity", "on") is True
    assert affinity("--scenario", "two-zones-adjacent", "--affinity", "off") is False
    listing = swarm("scenarios").stdout
    assert "clean " in listing and "affinity=false" in listing.split("clean ", 1)[1].splitlines()[0]


def test_the_injector_refuses_a_rate_of_zero_with_one_line() -> None:
    r = subprocess.run([sys.executable, "-m", "swarm.injector", "--target", "world", "--rate", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--rate: 0 must be above 0" in r.stderr and "Traceback" not in r.stderr


def test_watch_finds_the_run_whose_processes_file_changed_last(tmp_path: Path) -> None:
    from swarm.watch import latest_run, run_endpoint

    assert latest_run(tmp_path / "runs") is None
    for name, port, when in (("old", 1, 1000), ("new", 2, 2000)):
        f = tmp_path / "runs" / name / "processes.json"
        f.parent.mkdir(parents=True)
        f.write_text(json.dumps({"endpoint": f"tcp/127.0.0.1:{port}", "swarm": name}))
        os.utime(f, (when, when))
    assert latest_run(tmp_path / "runs") == tmp_path / "runs" / "new"
    assert run_endpoint(tmp_path / "runs" / "old") == ("tcp/127.0.0.1:1", "old", None)
    (tmp_path / "runs" / "old" / "processes.json").write_text("{cut short")
    assert run_endpoint(tmp_path / "runs" / "old") is None


def test_a_run_into_a_used_folder_drops_robots_an_earlier_larger_run_left(tmp_path: Path) -> None:
    from swarm.launcher import _drop_other_runs_robots

    for rid in ("r00", "r01", "r02", "r03"):
        (tmp_path / "robots" / rid).mkdir(parents=True)
        (tmp_path / "logs").mkdir(exist_ok=True)
        (tmp_path / "logs" / f"{rid}.log").write_text("")
    (tmp_path / "logs" / "world.log").write_text("")
    (tmp_path / "robots" / "readme").mkdir()  # not a robot's folder: stays
    _drop_other_runs_robots(tmp_path, ["r00", "r01"])
    assert sorted(p.name for p in (tmp_path / "robots").iterdir()) == ["r00", "r01", "readme"]
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["r00.log", "r01.log", "world.log"]


def test_merge_refuses_a_swarm_sim_folder_with_one_line(tmp_path: Path) -> None:
    assert swarm("sim", "--steps", "20", "--robots", "3", "--out", str(tmp_path), "--quiet").returncode == 0
    r = swarm("merge", str(tmp_path))
    assert r.returncode == 2 and "holds a swarm sim run" in r.stderr and "Traceback" not in r.stderr


def test_merge_names_a_damaged_robot_folder_or_a_missing_file_in_one_line(tmp_path: Path) -> None:
    assert swarm("sim", "--steps", "20", "--robots", "3", "--out", str(tmp_path), "--quiet").returncode == 0
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "engine": "distributed"}))  # as a world's
    (tmp_path / "robots" / "r01").mkdir(parents=True)
    (tmp_path / "robots" / "r01" / "robot.json").write_text("{cut short")
    r = swarm("merge", str(tmp_path))
    assert r.returncode == 2 and "r01/robot.json is damaged" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "robots" / "r01" / "robot.json").write_text('{"x": 1}')  # was merged as r01's, counters 0
    r = swarm("merge", str(tmp_path))
    assert r.returncode == 2 and "r01/robot.json is not robot r01's" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "robots" / "r01" / "robot.json").unlink()
    (tmp_path / "metrics.csv").unlink()
    r = swarm("merge", str(tmp_path))
    assert r.returncode == 2 and "metrics.csv is missing" in r.stderr and "Traceback" not in r.stderr


def test_a_merge_that_fails_halfway_through_metrics_csv_leaves_the_worlds_rows_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """swarm merge rewrites the world's metrics.csv with the robots' columns, and a merge done again (a
    `--resume`, a later `swarm merge`) reads it back: one that dies halfway through it (here the disk fills
    after half its rows) must leave the old file, or the next merge keeps only the rows that were written."""
    import csv

    from swarm.cli import main

    assert swarm("sim", "--steps", "200", "--robots", "3", "--log-every", "10", "--out", str(tmp_path),
                 "--quiet").returncode == 0
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "engine": "distributed"}))  # as a world's
    before = (tmp_path / "metrics.csv").read_text()
    assert before.count("\n") == 21  # the header and a row every 10 ticks
    write_rows = csv.DictWriter.writerows

    def half_then_full_disk(self: csv.DictWriter, rows: list[dict]) -> None:
        write_rows(self, rows[: len(rows) // 2])
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(csv.DictWriter, "writerows", half_then_full_disk)
    assert main(["merge", str(tmp_path)]) == 2  # cmd_merge says what it could not do in one line
    assert "No space left on device" in capsys.readouterr().err
    assert (tmp_path / "metrics.csv").read_text() == before
    assert not list(tmp_path.glob(".metrics.csv.*"))  # no temporary file left behind either


def test_config_json_names_the_commit_of_the_code_that_ran(tmp_path: Path) -> None:
    """`version` stays 0.1.0 across commits: from a checkout, config.json also says which commit ran."""
    import shutil

    assert swarm("sim", "--steps", "20", "--robots", "3", "--out", str(tmp_path), "--quiet").returncode == 0
    commit = json.loads((tmp_path / "config.json").read_text())["commit"]
    root = Path(__file__).resolve().parent.parent
    if shutil.which("git") is None or not (root / ".git").exists():
        assert commit is None  # an installed package: nothing to name
        return
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert commit in (head, head + "+dirty")


def test_merge_leaves_out_a_killed_robots_folder_of_another_run_by_its_saved_brain(tmp_path: Path) -> None:
    """A robot killed before it wrote robot.json has only its saved brain: that carries the run id too."""
    from swarm.brain import Body, Brains
    from swarm.params import BrainParams
    from swarm.robot_service import RobotConfig, RobotNode
    from swarm.transport import MemoryBus, MemoryTransport
    from worldsim.scenario import load_scenario

    assert swarm("sim", "--steps", "20", "--robots", "3", "--out", str(tmp_path), "--quiet").returncode == 0
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "engine": "distributed"}))  # as a world's
    body = Body.of(load_scenario("clean").with_overrides(robots=3))
    node = RobotNode(MemoryTransport(MemoryBus()), Brains([1], BrainParams(), body, 9),
                     RobotConfig(rid="r01", state_dir=tmp_path / "robots" / "r01", run_id="0123456789abcdef"))
    node.persist()  # a saved brain of another run, and no robot.json
    r = swarm("merge", str(tmp_path))
    assert r.returncode == 0 and "left out 1 robot folders of another run (r01)" in r.stderr
    # the folder's genomes_end.npz listed every robot, r01's among them: with robots missing, none is kept
    assert not (tmp_path / "genomes_end.npz").exists()


def test_a_robots_part_started_afresh_over_saved_states_of_its_run_says_so(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """A host's robots part restarted mid-run without --resume cleared its robots' saves without a word (a user's
    audit): they started their lives afresh beside a world running on."""
    from swarm.brain import Body, Brains
    from swarm.launcher import _note_saved_robots
    from swarm.params import BrainParams
    from swarm.robot_service import RobotConfig, RobotNode
    from swarm.transport import MemoryBus, MemoryTransport
    from worldsim.scenario import load_scenario

    body = Body.of(load_scenario("clean").with_overrides(robots=3))
    node = RobotNode(MemoryTransport(MemoryBus()), Brains([1], BrainParams(), body, 9),
                     RobotConfig(rid="r01", state_dir=tmp_path / "robots" / "r01", run_id="0123456789abcdef"))
    node.persist()
    _note_saved_robots(tmp_path, ["r00", "r01", "r02"], "fedcba9876543210")  # another run's saves: not this run
    assert capsys.readouterr().err == ""
    _note_saved_robots(tmp_path, ["r00", "r01", "r02"], "0123456789abcdef")
    assert "note: 1 robots (r01) had saved states of this run; started without --resume" in capsys.readouterr().err


RUN_5 = ["run", "--robots", "5", "--steps", "10", "--out", "{out}"]


@pytest.mark.parametrize("lock, who, commands", [
    (".robot.lock", "robot process", [["robot", "--id", "r00", "--robots", "5", "--state-dir", "{out}"]]),
    # a run whose robot r00 is alive: another run into the folder would clear that robot's saves
    ("robots/r00/.robot.lock", "robot process", [RUN_5, ["run", "--only", "robots", "-e", "tcp/127.0.0.1:1",
                                                          "--robots", "5", "--steps", "10", "--out", "{out}"]]),
    (".world.lock", "swarm sim or world", [["sim", "--robots", "5", "--steps", "10", "--out", "{out}"], RUN_5,
                                            # a sweep wrote its seeds beside a sim's results
                                            ["sweep", "--seeds", "1", "--robots", "5", "--steps", "10", "--out",
                                             "{out}"]]),
    (".run-all.lock", "swarm run", [RUN_5]),
    (".sweep.lock", "swarm sweep", [["sweep", "--seeds", "1-2", "--robots", "5", "--steps", "10", "--out", "{out}"]]),
])
def test_a_second_writer_into_a_folder_in_use_is_refused_with_one_line(lock: str, who: str, commands: list[list[str]],
                                                                       tmp_path: Path) -> None:
    """Two robot processes with one state folder, or a run started into a folder a run (or a sim) is
    writing, would overwrite each other's saves and results: the second is refused, naming the pid,
    before it clears or writes anything."""
    out = tmp_path / "held"
    held = (out / lock).parent
    held.mkdir(parents=True)
    with folder_holder(held, Path(lock).name, who) as holder:
        # what the first writer wrote (results, or a robot's rows) must still be there after
        for name in ("summary.json", "status.jsonl"):
            (held / name).write_text("{}")
        for args in commands:
            r = swarm(*[a.format(out=out) for a in args], timeout=60)
            assert r.returncode == 2, (args, r.stderr)
            assert f"is in use by another {who} (pid {holder.pid})" in r.stderr and "Traceback" not in r.stderr
        assert all((held / name).read_text() == "{}" for name in ("summary.json", "status.jsonl"))


def test_flags_are_taken_only_in_full(tmp_path: Path) -> None:
    """With abbreviations, `sweep --seeds 1-2 --seed 3` ran seed 3 only (--seed taken for --seeds) and
    `--rob 5` was --robots 5: every parser of swarm refuses a flag it does not have in full."""
    import argparse

    from swarm.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert not parser.allow_abbrev and not [name for name, p in commands.items() if p.allow_abbrev]
    for args, unknown in ((["sweep", "--seeds", "1-2", "--seed", "3", "--jobs", "1"], "--seed 3"),
                          (["sim", "--rob", "2"], "--rob 2")):
        r = swarm(*args, "--steps", "5", "--out", str(tmp_path / args[0]), "--quiet")
        assert r.returncode == 2 and f"unrecognized arguments: {unknown}" in r.stderr, r.stderr
        assert not (tmp_path / args[0]).exists()


def test_help_names_each_flags_default_and_every_argument_has_help(monkeypatch: pytest.MonkeyPatch) -> None:
    import argparse

    from swarm.cli import COMMANDS, build_parser

    monkeypatch.setenv("COLUMNS", "1000")  # one line a flag
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert set(commands) == set(COMMANDS)  # every sub-parser runs a command, and every command has one
    for name, p in commands.items():
        missing = [a.dest for a in p._actions if not a.help]
        assert not missing, (name, missing)

    def help_of(name: str, flag: str) -> str:
        """The flag's entry in the help: its line, and the next when its text starts on a line of its own."""
        lines = commands[name].format_help().splitlines()
        at = next(i for i, line in enumerate(lines) if line.startswith(f"  {flag} "))
        more = lines[at + 1] if at + 1 < len(lines) and lines[at + 1].startswith(" " * 6) else ""
        return " ".join(f"{lines[at]} {more}".split())

    for name, flag, default in [("run", "--deadline", "2.0"), ("run", "--max-restarts", "5"), ("run", "--swarm",
                                "default"), ("run", "--log-every", "100"), ("robot", "--query-timeout", "0.5"),
                                ("robot", "--world-timeout", "30.0"), ("bench", "--policy", "evolve")]:
        assert help_of(name, flag).endswith(f"(default: {default})"), (name, flag)
    assert "no effect" in help_of("robot", "--quiet")
    # a sweep draws no progress bar; its --quiet said "no progress bar, only the summary line"
    assert "progress bar" not in help_of("sweep", "--quiet") and "each seed" in help_of("sweep", "--quiet")


def test_the_summary_line_shows_a_figure_not_measured_as_a_dash_not_as_none() -> None:
    from swarm.cli import summary_line

    line = summary_line({"scenario": "clean", "seed": 1, "steady_dirt_per_cell": 81.26, "revisit_interval": None,
                         "steps_to_stable": None, "species": 3, "steps_per_second": 550.4}, Path("runs/x"))
    assert line.splitlines()[0] == ("clean seed 1: steady_dirt_per_cell=81.26 revisit_interval=- steps_to_stable=- "
                                    "species=3 steps_per_second=550.4")


def test_resume_refuses_a_run_of_another_version_of_the_code_in_one_line(tmp_path: Path) -> None:
    """A run saved before a change that moved every trace (its config has no trace_version, or another): its
    states would not carry the same run on, whatever the flags say."""
    args = ["--robots", "2", "--steps", "40", "--out", str(tmp_path / "run"), "--quiet"]
    assert swarm("run", *args).returncode == 0
    path = tmp_path / "run" / "run_config.json"
    config = json.loads(path.read_text())
    from swarm.runconfig import TRACE_VERSION

    assert config["trace_version"] == TRACE_VERSION
    del config["trace_version"]  # as a run started before there was one wrote it
    path.write_text(json.dumps(config))
    r = swarm("run", *args, "--resume")
    assert r.returncode == 2 and "holds a run of another version of this code (trace version 1" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_python_dash_m_swarm_is_the_swarm_command() -> None:
    """Where no `swarm` script is on the PATH (a bare checkout, another venv's python), `python -m swarm`
    failed: the package had no __main__."""
    r = subprocess.run([sys.executable, "-m", "swarm", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("swarm "), r.stdout + r.stderr


@pytest.mark.parametrize("args", [["bench", "--robots", "5", "--steps", "5"],
                                  ["sim", "--robots", "2", "--steps", "5", "--quiet", "--out", "OUT"]])
def test_a_run_too_large_for_the_memory_is_one_line(args: list[str], tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """`swarm bench --robots 100000` (the world's pairs of robots: 149 GiB) and `swarm sim --param centres=1e9`
    (a genome of 14e9 genes) were numpy's MemoryError traceback. The allocation is made to fail here: with memory
    overcommitted, the real one may succeed and the kernel kill the process later instead."""
    from swarm.cli import main
    from worldsim import world

    def too_large(*_args: object, **_kwargs: object) -> None:
        raise MemoryError("Unable to allocate 149. GiB for an array with shape (9999900000, 2) and data type int64")

    monkeypatch.setattr(world.World, "__init__", too_large)
    assert main([str(tmp_path / "out") if a == "OUT" else a for a in args]) == 1
    err = capsys.readouterr().err
    assert err.startswith("swarm: error: not enough memory: Unable to allocate 149. GiB") and err.count("\n") == 1, err
