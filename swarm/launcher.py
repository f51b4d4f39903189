"""`swarm run`: the world and N robots as separate OS processes on this host, supervised.

Children are spawned (never forked from a process holding a session), each in its own session
and process group, with a parent-death signal so none outlives a killed launcher. Ctrl-C or
SIGTERM stops them all: SIGTERM first, SIGKILL for whatever is left after a grace period.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm import wire
from swarm.recorder import write_json_atomic
from swarm.runconfig import RunSpec

GRACE_SECONDS = 3.0  # SIGTERM to SIGKILL; together with the poll interval, every child is gone within 5 s
PR_SET_PDEATHSIG = 1


class LaunchError(RuntimeError):
    pass


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    rss_max: float = 0.0


@dataclass
class Supervisor:
    logs: Path
    children: list[Child] = field(default_factory=list)

    def spawn(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Child:
        self.logs.mkdir(parents=True, exist_ok=True)
        log = self.logs / f"{name}.log"
        with open(log, "wb") as fh:
            proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, preexec_fn=_die_with_parent, env=env)
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def sample_memory(self) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                c.rss_max = max(c.rss_max, rss_mb(c.proc.pid) or 0.0)

    def alive(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is None]

    def wait_all(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while self.alive() and time.monotonic() < end:
            time.sleep(0.05)
        return not self.alive()

    def stop_all(self, grace: float = GRACE_SECONDS) -> None:
        for c in self.alive():
            _signal_group(c.proc, signal.SIGTERM)
        if not self.wait_all(grace):
            for c in self.alive():
                _signal_group(c.proc, signal.SIGKILL)
            self.wait_all(1.0)


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _python_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *args]


def run_swarm(spec: RunSpec, out: Path, swarm: str = "default", world_flags: list[str] | None = None,
              progress=None, robot_ids: list[str] | None = None) -> dict[str, Any]:
    """Run a whole swarm on this host; returns the merged summary."""
    from swarm.merge import merge_run

    out.mkdir(parents=True, exist_ok=True)
    for stale in ("summary.json", "metrics.csv", "trace.npy"):
        (out / stale).unlink(missing_ok=True)
    run_config = out / "run_config.json"
    write_json_atomic(run_config, spec.to_config("distributed", swarm=swarm))
    ids = robot_ids or [wire.robot_id(i, spec.robots) for i in range(spec.robots)]
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sup = Supervisor(out / "logs")
    started = time.perf_counter()
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def interrupted(signum, frame):
        raise KeyboardInterrupt

    for s in previous:
        signal.signal(s, interrupted)
    try:
        world = sup.spawn("world", _python_cli("world", "--run-config", str(run_config), "--out", str(out),
                                               "--swarm", swarm, "--listen", endpoint, "--quiet",
                                               *(world_flags or [])))
        robots = [sup.spawn(rid, _python_cli("robot", "--id", rid, "--run-config", str(run_config), "--swarm", swarm,
                                             "--connect", endpoint, "--listen", "tcp/127.0.0.1:0",
                                             "--state-dir", str(out / "robots" / rid)))
                  for rid in ids]
        write_json_atomic(out / "processes.json", {"endpoint": endpoint, "swarm": swarm,
                                                   "pids": {c.name: c.proc.pid for c in sup.children}})
        last_sample = 0.0
        while world.proc.poll() is None:
            time.sleep(0.1)
            now = time.monotonic()
            if now - last_sample > 1.0:
                sup.sample_memory()
                last_sample = now
                if progress is not None:
                    progress(ticks_done(out), spec.steps)
        if world.proc.returncode != 0:
            raise LaunchError(f"the world exited with status {world.proc.returncode}; see {world.log}")
        # the robots got `control end`: give them a moment to write their state and leave
        sup.wait_all(5.0)
    finally:
        sup.stop_all()
        for s, handler in previous.items():
            signal.signal(s, handler)
    summary = merge_run(out, spec, ids)
    rss = [c.rss_max for c in robots if c.rss_max > 0]
    summary.update(
        engine="distributed", processes=1 + len(robots), wall_seconds_total=time.perf_counter() - started,
        robot_exit_codes={c.name: c.proc.returncode for c in robots},
        world_rss_mb=world.rss_max or None,
        robot_rss_mb_max=max(rss) if rss else None, robot_rss_mb_mean=sum(rss) / len(rss) if rss else None,
    )
    write_json_atomic(out / "summary.json", summary)
    return summary


def ticks_done(out: Path) -> int:
    """The last tick written to a run's metrics.csv (0 before the first interval)."""
    try:
        with open(out / "metrics.csv") as fh:
            lines = fh.read().splitlines()
        return int(lines[-1].split(",")[0]) if len(lines) > 1 else 0
    except (OSError, ValueError):
        return 0
