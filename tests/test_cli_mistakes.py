"""A user's mistakes on the command line: each is one `swarm: error:` line, status 2, no traceback, nothing half
printed before it, and no output folder left behind."""

from pathlib import Path

import pytest
from procs import swarm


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
