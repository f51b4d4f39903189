"""Child processes of `swarm run`, supervised: spawned (never forked from a process holding a
session), each in its own session and process group, with a parent-death signal so none outlives a
killed launcher, and restarted on failure within a budget.

Restart policy: a child that exits with a non-zero status (or is killed by a signal) while the run
is going is started again after a backoff (doubling from `backoff` up to `backoff_max`), with its
`resume` command line (which tells it to pick up its persisted state). At most `max_restarts`
restarts within `window` seconds; past that budget the child is marked dead and left alone, so a
process that cannot start is not retried forever. A child that exits with status 0 is done; one
that exits with a status no restart can help (`final_statuses`) is marked dead at once.
"""

from __future__ import annotations

import ctypes
import functools
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

GRACE_SECONDS = 3.0  # SIGTERM to SIGKILL; together with the poll interval, every child is gone within 5 s
PR_SET_PDEATHSIG = 1
PROC = Path("/proc")  # where a process's arguments and state are read (a test scripts its own)
EXEC_SETTLE_SECONDS = 0.5  # a process mid-exec has its arguments within ~1 ms here, far less than this
# The parent-death signal of the processes the world needs to end its tick (robots, the router): with SIGTERM,
# a killed launcher stopped them in the same instant as the world, which then lost the acts of the tick in hand,
# and a resumed run was another run. On it they stop once the world has (swarm.processes, ORPHAN_GRACE at most).
PARENT_GONE = signal.SIGUSR1


def die_with_parent(sig: int, parent: int) -> None:  # runs in the child between fork and exec
    """Have the kernel send `sig` when the parent dies; a parent (its pid) gone before the prctl took, sent now."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, sig)
    except OSError:
        return
    if os.getppid() != parent:
        os.kill(os.getpid(), sig)


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


IN_USE = 6  # exit status of a world beside another world of its swarm, or of a robot whose id runs already


@dataclass(frozen=True)
class RestartPolicy:
    on_failure: bool = True
    max_restarts: int = 5
    window: float = 60.0  # seconds over which restarts are counted against max_restarts
    backoff: float = 0.2  # seconds before the first restart: a killed robot is back well within 5 s
    backoff_max: float = 4.0
    # exit statuses no restart can help: 4, a robot started for another run than its world's
    # (swarm.robot_service.RUN_MISMATCH); 5, a world whose checkpoint is damaged (swarm.world_files.UNRESUMABLE);
    # 6, a world beside another world of its swarm, or a robot whose id another process runs (IN_USE: each
    # waited a lease and a second for the other's token to go, so the other is there; restarted, a part beside
    # it tried every 12-14 s for ever, with nothing on its terminal). Marked dead at once instead of failing
    # max_restarts times. Not 2: it is also a robot that could not reach its router yet, which the next try fixes
    final_statuses: frozenset[int] = frozenset({4, 5, 6})

    @classmethod
    def never(cls) -> RestartPolicy:
        return cls(on_failure=False)


@dataclass
class Child:
    name: str
    argv: list[str]
    resume_argv: list[str]
    log: Path
    proc: subprocess.Popen
    rss_max: float = 0.0
    restarts: list[float] = field(default_factory=list)  # monotonic times of each restart
    exits: list[int] = field(default_factory=list)  # every exit status seen, in order
    due: float | None = None  # when a pending restart is due
    dead: bool = False  # past its restart budget
    env: dict[str, str] | None = None
    pass_fds: tuple[int, ...] = ()  # descriptors the child inherits, at every restart (a lock held for it)
    death_signal: int = signal.SIGTERM  # what the child gets when its parent dies (PARENT_GONE: once the world stops)

    @property
    def done(self) -> bool:
        """Exited for good: status 0, or dead, or failed with no restart pending. Only once `supervise`
        has seen this exit: a child that failed a moment ago is not done, its restart is yet to be decided."""
        return self.proc.poll() is not None and len(self.exits) > len(self.restarts) and self.due is None


@dataclass
class Supervisor:
    logs: Path
    policy: RestartPolicy = field(default_factory=RestartPolicy.never)
    children: list[Child] = field(default_factory=list)
    on_change: Callable[[], None] | None = None  # called after every (re)spawn, e.g. to rewrite processes.json
    events: list[dict] = field(default_factory=list)
    stopping: bool = False

    def spawn(self, name: str, argv: list[str], resume_argv: list[str] | None = None,
              env: dict[str, str] | None = None, pass_fds: tuple[int, ...] = (),
              death_signal: int = signal.SIGTERM) -> Child:
        self.logs.mkdir(parents=True, exist_ok=True)
        log = self.logs / f"{name}.log"
        child = Child(name, argv, resume_argv or argv, log, self._popen(argv, log, "wb", env, pass_fds, death_signal),
                      env=env, pass_fds=pass_fds, death_signal=death_signal)
        self.children.append(child)
        self._changed()
        return child

    @staticmethod
    def _popen(argv: list[str], log: Path, mode: str, env: dict[str, str] | None,
               pass_fds: tuple[int, ...] = (), death_signal: int = signal.SIGTERM) -> subprocess.Popen:
        gone = functools.partial(die_with_parent, death_signal, os.getpid())
        with open(log, mode) as fh:
            return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True, preexec_fn=gone, env=env, pass_fds=pass_fds)

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    def supervise(self) -> None:
        """Notice failed children and restart them within the policy; call this often."""
        now = time.monotonic()
        for c in self.children:
            code = c.proc.poll()
            if code is None or c.dead or self.stopping:
                continue
            if c.due is None:
                if len(c.exits) < len(c.restarts) + 1:
                    c.exits.append(code)
                if code == 0 or not self.policy.on_failure:
                    continue
                recent = [t for t in c.restarts if now - t < self.policy.window]
                if len(recent) >= self.policy.max_restarts or code in self.policy.final_statuses:
                    c.dead = True
                    self.events.append({"t": time.time(), "child": c.name, "event": "dead", "status": code})
                    continue
                c.due = now + min(self.policy.backoff * 2 ** len(recent), self.policy.backoff_max)
                self.events.append({"t": time.time(), "child": c.name, "event": "failed", "status": code})
            elif now >= c.due:
                try:  # a note for the reader of the log: a full disk must not stop the restart
                    with open(c.log, "ab") as fh:
                        fh.write(f"\n--- supervisor: restart {len(c.restarts) + 1} after status {code}\n".encode())
                except OSError:
                    pass
                c.proc = self._popen(c.resume_argv, c.log, "ab", c.env, c.pass_fds, c.death_signal)
                c.restarts.append(now)
                c.due = None
                self.events.append({"t": time.time(), "child": c.name, "event": "restarted", "pid": c.proc.pid})
                self._changed()

    def sample_memory(self) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                c.rss_max = max(c.rss_max, rss_mb(c.proc.pid) or 0.0)

    def alive(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is None]

    def wait_all(self, timeout: float, among: list[Child] | None = None) -> bool:
        """Wait until every child (or every one of `among`) has exited, at most `timeout` seconds."""
        end = time.monotonic() + timeout
        pool = self.children if among is None else among
        while any(c.proc.poll() is None for c in pool) and time.monotonic() < end:
            time.sleep(0.05)
        return all(c.proc.poll() is not None for c in pool)

    def stop_all(self, grace: float = GRACE_SECONDS, first: Child | None = None, first_grace: float = 0.0) -> None:
        """SIGTERM every child, SIGKILL what is left after `grace`. `first` is stopped alone before the
        rest and given `first_grace` to exit: the world, so that it ends the tick in hand with every
        robot still there to act on it and to answer its peers (a robot stopped mid-tick leaves the
        others' judgements of that tick without its state, and a resumed run would not be the same run)."""
        self.stopping = True
        for c in self.children:
            c.due = None
        if first is not None and first.proc.poll() is None:
            signal_group(first.proc, signal.SIGTERM)
            self.wait_all(first_grace, among=[first])
        for c in self.alive():
            signal_group(c.proc, signal.SIGTERM)
        if not self.wait_all(grace):
            for c in self.alive():
                signal_group(c.proc, signal.SIGKILL)
            self.wait_all(1.0)

    def report(self) -> dict[str, dict]:
        return {c.name: {"restarts": len(c.restarts), "dead": c.dead, "exit": c.proc.returncode,
                         "exits": c.exits} for c in self.children}


def kill_run_leftovers(folder: Path) -> None:
    """SIGKILL what a `swarm run` in `folder` may have left when it was itself killed: each child is in a
    session of its own, and gets only its parent-death signal when its parent dies (SIGTERM, or PARENT_GONE,
    on which robots wait for the world's end), which a paused one never acts on."""
    for pid in run_pids(folder).values():
        try:
            os.killpg(pid, signal.SIGKILL)
        except OSError:
            pass


# where each process of a `swarm run` names its folder F: the world's --out F and --run-config F/run_config.json,
# a robot's --run-config F/run_config.json and --state-dir F/robots/<id>
RUN_FOLDER_OF = {b"--out": lambda p: p, b"--run-config": lambda p: p.parent, b"--state-dir": lambda p: p.parent.parent}


def run_pids(folder: Path) -> dict[str, int]:
    """The processes this folder's processes.json lists that are still this run's: those whose flags name
    this very folder as their run's (paths resolved against the process's own working directory). A
    reused pid, the file of an earlier run whose pids now belong to others, or a run in `runs/chaos-s10`
    beside `runs/chaos-s1`, is left out: nothing signals a process not its own."""
    try:
        pids = json.loads((folder / "processes.json").read_text())["pids"]
        listed = {str(name): int(pid) for name, pid in pids.items()}
    except (OSError, ValueError, KeyError, AttributeError, TypeError):
        return {}
    home = folder.resolve()
    return {name: pid for name, pid in listed.items() if home in _run_folders(pid)}


def _run_folders(pid: int) -> set[Path]:
    """The run folders a swarm process's flags name (see RUN_FOLDER_OF); none for another program."""
    try:
        argv = _command_line(pid).split(b"\0")
        cwd = Path(os.readlink(PROC / str(pid) / "cwd"))
    except OSError:
        return set()
    if b"swarm.cli" not in argv:
        return set()
    return {RUN_FOLDER_OF[flag]((cwd / os.fsdecode(value)).resolve())
            for flag, value in zip(argv, argv[1:], strict=False) if flag in RUN_FOLDER_OF and value}


def _command_line(pid: int) -> bytes:
    """/proc/<pid>/cmdline, waited for while a process is between its exec and its new arguments: the kernel
    closes the exec's close-on-exec pipe (where Popen returns) before it sets them, so a process just
    spawned reads as empty, up to a few ms on a loaded machine (190 of 300 spawns here read so at once).
    A zombie or a kernel thread stays empty, and is not waited for."""
    proc = PROC / str(pid)
    deadline = time.monotonic() + EXEC_SETTLE_SECONDS
    while not (argv := (proc / "cmdline").read_bytes()) and time.monotonic() < deadline:
        state, ppid = (proc / "stat").read_text().rpartition(")")[2].split()[:2]
        if state in ("Z", "X") or pid == 2 or ppid == "2":  # a zombie, kthreadd or a kernel thread
            break
        time.sleep(0.002)
    return argv


def last_error(log: Path) -> str:
    """': <what>' from a child's last `swarm: error: <what>` line, or nothing."""
    try:
        lines = log.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    last = lines[-1] if lines else ""
    return f": {last.removeprefix('swarm: error: ')}" if last.startswith("swarm: error: ") else ""


def signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass
