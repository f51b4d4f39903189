"""Which processes a run folder's processes.json still names as that run's (swarm.supervisor.run_pids): what
`swarm chaos` kills and what a killed `swarm run`'s leftovers are, read from /proc."""
import sys
import time
from pathlib import Path

import pytest


def test_a_runs_pids_are_those_that_name_this_very_folder_relative_paths_too(tmp_path: Path) -> None:
    """`runs/chaos-s10` is not `runs/chaos-s1` (a substring match took it for it), and a child started
    with a relative --out in another working directory is still this run's."""
    import json
    import subprocess

    from swarm.supervisor import run_pids

    sleep = "import time; time.sleep(60)"
    home, sibling = tmp_path / "runs" / "chaos-s1", tmp_path / "runs" / "chaos-s10"
    for f in (home, sibling):
        (f / "robots").mkdir(parents=True)
    procs = {
        "world": subprocess.Popen([sys.executable, "-c", sleep, "swarm.cli", "world", "--out", "runs/chaos-s1"],
                                  cwd=tmp_path),  # relative, from the folder above
        "r00": subprocess.Popen([sys.executable, "-c", sleep, "swarm.cli", "robot", "--state-dir",
                                 str(home / "robots" / "r00")]),
        "r01": subprocess.Popen([sys.executable, "-c", sleep, "swarm.cli", "robot", "--state-dir",
                                 str(sibling / "robots" / "r01")]),  # the sibling run's
        "r02": subprocess.Popen([sys.executable, "-c", sleep, "--state-dir", str(home / "robots" / "r02")]),
    }  # r02: not a swarm process
    try:
        (home / "processes.json").write_text(json.dumps({"pids": {n: p.pid for n, p in procs.items()}}))
        assert run_pids(home) == {"world": procs["world"].pid, "r00": procs["r00"].pid}
    finally:
        for p in procs.values():
            p.kill()
            p.wait(10)


def test_a_process_just_spawned_is_its_runs_though_its_arguments_are_not_yet_set(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Popen returns when the exec closes its pipe, before the kernel sets the new arguments, so a process
    just spawned reads an empty /proc/<pid>/cmdline (a CI run missed a robot so). Over a scripted /proc: a
    process whose arguments come 50 ms late is still its run's; a zombie, empty for good, is not waited for."""
    import json
    import threading

    from swarm import supervisor

    home, proc = tmp_path / "run", tmp_path / "proc"
    (home / "robots").mkdir(parents=True)
    for pid, state in ((4242, "R"), (4343, "Z")):
        (proc / str(pid)).mkdir(parents=True)
        (proc / str(pid) / "cmdline").write_bytes(b"")
        (proc / str(pid) / "stat").write_text(f"{pid} (python3 (x)) {state} 1 {pid} {pid} 0 -1")
        (proc / str(pid) / "cwd").symlink_to(tmp_path)
    args = b"\0".join([b"python", b"-m", b"swarm.cli", b"robot", b"--state-dir", b"run/robots/r00", b""])
    monkeypatch.setattr(supervisor, "PROC", proc)
    (home / "processes.json").write_text(json.dumps({"pids": {"r00": 4242}}))
    late = threading.Timer(0.05, (proc / "4242" / "cmdline").write_bytes, (args,))  # s: well within the wait
    late.start()
    try:
        assert supervisor.run_pids(home) == {"r00": 4242}
    finally:
        late.cancel()
    monkeypatch.setattr(supervisor, "EXEC_SETTLE_SECONDS", 30.0)  # s: a zombie waited for would take all of it
    (home / "processes.json").write_text(json.dumps({"pids": {"rz": 4343}}))
    began = time.monotonic()
    assert supervisor.run_pids(home) == {} and time.monotonic() - began < 10
