"""The supervisor's restart policy over real child processes."""

import signal
import sys
import time
from pathlib import Path

from swarm.supervisor import RestartPolicy, Supervisor

# s at most until every child's fate is decided: its restarts (0.2 + 0.4 s of backoff) and three interpreter
# starts, ~0.7 s idle. A ceiling, not a duration: a fixed 3 s of polling ran out on a loaded machine whose
# starts took ~1 s each, before the last restart was seen
DECIDED = 30.0


def _supervise(sup: Supervisor, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sup.supervise()
        time.sleep(0.05)


def _supervise_until_decided(sup: Supervisor) -> None:
    """Until every child is done (exited 0, dead, or failed with no restart pending), DECIDED at most."""
    end = time.monotonic() + DECIDED
    while not all(c.done for c in sup.children) and time.monotonic() < end:
        sup.supervise()
        time.sleep(0.05)


def test_a_failing_child_is_restarted_but_a_final_status_is_not(tmp_path: Path) -> None:
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=2, window=60.0))
    failing = sup.spawn("failing", [sys.executable, "-c", "raise SystemExit(1)"])
    other_run = sup.spawn("other-run", [sys.executable, "-c", "raise SystemExit(4)"])
    damaged = sup.spawn("world", [sys.executable, "-c", "raise SystemExit(5)"])
    try:
        _supervise_until_decided(sup)
    finally:
        sup.stop_all()
    assert len(failing.restarts) == 2 and failing.dead  # its budget of restarts, then dead
    assert other_run.restarts == [] and other_run.dead  # status 4: another run's robot, dead at once
    assert other_run.exits == [4]
    assert damaged.restarts == [] and damaged.dead and damaged.exits == [5]  # a world's damaged checkpoint


def test_a_child_that_just_failed_is_not_done_before_the_supervisor_decides(tmp_path: Path) -> None:
    """The launcher polls `done` between supervise() calls: a world that died in between was taken for
    one that had finished, and the run stopped instead of restarting it."""
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=2, window=60.0))
    child = sup.spawn("world", [sys.executable, "-c", "raise SystemExit(1)"])
    try:
        child.proc.wait(30)
        assert not child.done  # exited, but no supervise() has seen it yet
        sup.supervise()
        assert not child.done and child.due is not None  # a restart is due
        finished = sup.spawn("finished", [sys.executable, "-c", "pass"])
        finished.proc.wait(30)
        sup.supervise()
        assert finished.done
    finally:
        sup.stop_all()


def test_the_leftovers_of_a_killed_run_are_killed_even_when_paused(tmp_path: Path) -> None:
    """A `swarm run` killed by a failing test or harness leaves children in sessions of their own; a paused
    one ignores the SIGTERM its parent's death sends. kill_run_leftovers finds them in processes.json."""
    import json
    import os
    import signal
    import subprocess

    from swarm.supervisor import kill_run_leftovers

    # stand-ins for the runtime's children: `-m swarm.cli ... --state-dir <folder>/robots/r00`
    sleep = "import time; time.sleep(60)"
    ours = str(tmp_path / "robots" / "r00")
    child = subprocess.Popen([sys.executable, "-c", sleep, "swarm.cli", "--state-dir", ours], start_new_session=True)
    bystander = subprocess.Popen([sys.executable, "-c", sleep, "swarm.cli", "--state-dir", "/elsewhere/robots/r01"],
                                 start_new_session=True)  # another run's process, under a reused pid
    try:
        os.kill(child.pid, signal.SIGSTOP)
        (tmp_path / "processes.json").write_text(json.dumps({"pids": {"r00": child.pid, "r01": bystander.pid}}))
        kill_run_leftovers(tmp_path)
        assert child.wait(10) == -signal.SIGKILL
        assert bystander.poll() is None  # not this folder's: left alone
    finally:
        for p in (child, bystander):
            p.kill()
            p.wait(10)


def test_restarts_back_off_and_only_recent_ones_count_against_the_budget(tmp_path: Path) -> None:
    """Each restart of a child failing at once waits twice the last (0.2, 0.4, 0.8 s...); restarts older
    than the window no longer count, so a child that fails now and then is never given up."""
    # a 0.3 s window: by the time a restarted child fails again (0.4 s of backoff), its older restarts
    # have left the window, so the budget of 2 is never used up
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=2, window=0.3, backoff=0.2, backoff_max=0.4))
    child = sup.spawn("flaky", [sys.executable, "-c", "raise SystemExit(1)"])
    try:
        _supervise(sup, 3.0)  # 3 s of restarts in which it must never be given up
        end = time.monotonic() + DECIDED  # and on, until its second restart (an interpreter's start: ~1 s loaded)
        while len(child.restarts) < 2 and time.monotonic() < end:
            sup.supervise()
            time.sleep(0.05)
        gaps = [b - a for a, b in zip(child.restarts, child.restarts[1:], strict=False)]
        assert len(child.restarts) >= 2 and all(g >= 0.4 for g in gaps)  # never sooner than the backoff
        assert not child.dead
    finally:
        sup.stop_all()
    strict = Supervisor(tmp_path / "logs2", RestartPolicy(max_restarts=2, window=60.0, backoff=0.2, backoff_max=0.4))
    child = strict.spawn("flaky", [sys.executable, "-c", "raise SystemExit(1)"])
    try:
        end = time.monotonic() + 20  # until it is given up: three quick failures, on a loaded machine too
        while not child.dead and time.monotonic() < end:
            strict.supervise()
            time.sleep(0.05)
        assert len(child.restarts) == 2 and child.dead  # within a 60 s window the budget runs out
    finally:
        strict.stop_all()


def test_stop_all_cancels_a_pending_restart_and_kills_a_child_that_ignores_sigterm(tmp_path: Path) -> None:
    import time

    sup = Supervisor(tmp_path / "logs", RestartPolicy(backoff=30.0))  # a restart due in 30 s, never reached
    failing = sup.spawn("failing", [sys.executable, "-c", "raise SystemExit(1)"])
    stubborn = sup.spawn("stubborn", [sys.executable, "-c",
                                      "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                                      "print('ready', flush=True); time.sleep(60)"])
    failing.proc.wait(30)
    sup.supervise()
    assert failing.due is not None
    deadline = time.monotonic() + 30  # the child's interpreter starting on a loaded machine
    while "ready" not in stubborn.log.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    t0 = time.monotonic()
    sup.stop_all(grace=0.5)
    assert stubborn.proc.poll() is not None and time.monotonic() - t0 < 5  # SIGKILL after the grace
    sup.supervise()
    assert failing.restarts == [] and failing.due is None  # the pending restart was dropped


def test_stop_all_stops_the_first_child_alone_and_waits_for_it(tmp_path: Path) -> None:
    """A Ctrl-C stops the world first: it ends the tick in hand while every robot is still there to act
    and answer its peers. A robot stopped at the same moment left a resumed run unlike the run."""
    import time

    sup = Supervisor(tmp_path / "logs", RestartPolicy())
    done = tmp_path / "world-finished-its-tick"
    # the "world" takes 0.5 s over its last tick after SIGTERM: long enough that a robot stopped at the
    # same time would see no file yet, short against the 10 s first grace
    world = sup.spawn("world", [sys.executable, "-c",
                                "import pathlib, signal, sys, time\n"
                                "def end(*_):\n time.sleep(0.5); pathlib.Path(sys.argv[1]).write_text('x'); "
                                "sys.exit(0)\n"
                                "signal.signal(signal.SIGTERM, end); print('ready', flush=True); time.sleep(60)",
                                str(done)])
    robot = sup.spawn("robot", [sys.executable, "-c",
                                "import pathlib, signal, sys\n"
                                "def end(*_):\n print('world done' if pathlib.Path(sys.argv[1]).exists() "
                                "else 'world busy', flush=True); sys.exit(0)\n"
                                "signal.signal(signal.SIGTERM, end); print('ready', flush=True); signal.pause()",
                                str(done)])
    deadline = time.monotonic() + 30  # the children's interpreters starting on a loaded machine
    while not all("ready" in c.log.read_text() for c in (world, robot)) and time.monotonic() < deadline:
        time.sleep(0.05)
    sup.stop_all(first=world, first_grace=10.0)
    assert world.proc.returncode == 0 and robot.proc.returncode == 0
    assert "world done" in robot.log.read_text()  # the robot was stopped only once the world had left


def test_a_child_ends_when_its_supervisor_is_killed(tmp_path: Path) -> None:
    """Children live in sessions of their own (a Ctrl-C to the terminal is the supervisor's alone), so
    a SIGKILLed supervisor's group kill cannot reach them: the parent-death signal must."""
    import os
    import signal
    import subprocess
    import time

    parent = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from swarm.supervisor import Supervisor\n"
        f"sup = Supervisor(Path({str(tmp_path)!r}) / 'logs')\n"
        "child = sup.spawn('sleeper', [sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print(child.proc.pid, flush=True)\n"
        "time.sleep(60)\n")], stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        child = int(parent.stdout.readline())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(10)
        end = time.monotonic() + 10  # the child's SIGTERM comes at once; 10 s for a loaded machine
        while time.monotonic() < end:
            try:
                with open(f"/proc/{child}/stat") as fh:
                    if fh.read().rsplit(")", 1)[1].split()[0] == "Z":
                        break
            except OSError:
                break
            time.sleep(0.05)
        else:
            os.killpg(child, signal.SIGKILL)
            raise AssertionError("the child outlived its killed supervisor by 10 s")
    finally:
        if parent.poll() is None:
            parent.kill()


def test_the_worlds_port_is_drawn_below_the_range_the_kernel_hands_out_itself() -> None:
    """The world binds its port a second after the launcher picked it, while its robots take `:0`
    ports and open connections: a port from the kernel's own range could be gone by then."""
    import socket
    from pathlib import Path

    from swarm.endpoints import FIRST_CHOSEN_PORT, free_port

    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = {free_port() for _ in range(20)}
    assert all(FIRST_CHOSEN_PORT <= p < low for p in ports) and len(ports) > 1  # drawn, not one fixed port
    for p in ports:
        with socket.socket() as s:
            s.bind(("127.0.0.1", p))  # and free


def test_status_2_is_restarted_since_a_robot_may_have_tried_its_router_too_early(tmp_path: Path) -> None:
    """Exit 2 is also "cannot open a Zenoh session": robots started a moment before the router listens
    exit so, and the next try joins. Made final once, two robots of a --router run stayed dead and
    the world waited its whole start timeout for them."""
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=2, window=60.0))
    child = sup.spawn("r00", [sys.executable, "-c", "raise SystemExit(2)"])
    try:
        _supervise_until_decided(sup)
    finally:
        sup.stop_all()
    assert len(child.restarts) == 2 and child.exits[:2] == [2, 2]


def test_wait_all_among_some_children_does_not_wait_for_the_others(tmp_path: Path) -> None:
    """At a run's end the launcher waits for its robots to leave, not for the router, which never does."""
    import time

    sup = Supervisor(tmp_path / "logs", RestartPolicy())
    quick = sup.spawn("r00", [sys.executable, "-c", "pass"])
    router = sup.spawn("router", [sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        t0 = time.monotonic()
        assert sup.wait_all(30.0, among=[quick]) and time.monotonic() - t0 < 20  # the interpreter's start
        assert router.proc.poll() is None
    finally:
        sup.stop_all()


def test_a_router_runs_clients_start_once_it_listens_and_a_router_that_fails_first_is_an_error(tmp_path: Path) -> None:
    """Clients started before their router listens cannot open a session and exit 2 (restarted, but
    noise in the logs); the launcher waits for the router's port instead, and names a router that fails."""
    import socket

    import pytest

    from swarm.endpoints import free_port, tcp_address
    from swarm.launcher import LaunchError, _wait_listening

    assert tcp_address("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert tcp_address("tls/[::1]:7447#iface=lo") == ("::1", 7447)
    assert tcp_address("udp/127.0.0.1:7447") is None and tcp_address("tcp/host") is None
    port = free_port()
    sup = Supervisor(tmp_path / "logs", RestartPolicy())
    late = sup.spawn("router", [sys.executable, "-c",  # listens 0.5 s after it starts: long past a first try
                                "import socket, time; time.sleep(0.5); s = socket.socket(); "
                                f"s.bind(('127.0.0.1', {port})); s.listen(); time.sleep(60)"])
    failing = sup.spawn("router2", [sys.executable, "-c",
                                    "print('swarm: error: cannot listen on tcp/127.0.0.1:1: in use'); "
                                    "raise SystemExit(1)"])
    try:
        _wait_listening(late, (f"tcp/127.0.0.1:{port}",), 30.0)  # 30: the interpreter's start on a busy host
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        with pytest.raises(LaunchError, match="router2 exited with status 1 before it listened: cannot listen"):
            _wait_listening(failing, ("tcp/127.0.0.1:1",), 30.0)
    finally:
        sup.stop_all()


def test_the_router_of_a_router_run_is_never_given_its_clients_mode() -> None:
    """`swarm run --mode client --router`: --mode client went to the router too, which then could not
    start ('no peer specified'), and every process restarted five times."""
    from swarm.endpoints import Network

    net = Network(zenoh_flags=("--mode", "client", "--cfg", "timestamping/enabled:true", "--lease-ms", "2000"),
                  router=True)
    assert net.router_flags() == ["--cfg", "timestamping/enabled:true", "--lease-ms", "2000", "--mode", "router"]
    assert "--mode" in net.robot_flags() and net.robot_flags()[net.robot_flags().index("--mode") + 1] == "client"


def test_a_child_keeps_its_parent_death_signal_across_restarts(tmp_path: Path) -> None:
    """Robots get PARENT_GONE, not SIGTERM, when the launcher dies (they wait for the world's end): a
    restarted robot must too, or a kill of the launcher after a robot's restart forks the run again."""
    from swarm.supervisor import PARENT_GONE

    says = ("import ctypes; sig = ctypes.c_int(); ctypes.CDLL('libc.so.6').prctl(2, ctypes.byref(sig)); "  # GET
            "print('pdeathsig', sig.value, flush=True); raise SystemExit(1)")
    sup = Supervisor(tmp_path / "logs", RestartPolicy(max_restarts=1, window=60.0))
    robot = sup.spawn("r00", [sys.executable, "-c", says], death_signal=PARENT_GONE)
    world = sup.spawn("world", [sys.executable, "-c", says])
    try:
        _supervise_until_decided(sup)
    finally:
        sup.stop_all()
    assert len(robot.restarts) == 1 and len(world.restarts) == 1
    for child, sig in ((robot, PARENT_GONE), (world, signal.SIGTERM)):
        said = [line for line in child.log.read_text().splitlines() if line.startswith("pdeathsig")]
        assert said == [f"pdeathsig {int(sig)}"] * 2, said


def test_a_whole_swarms_robots_wait_for_their_world_to_listen_but_not_for_one_that_exits_or_is_slow(
        tmp_path: Path) -> None:
    """`swarm run` starts the robots once the world listens (a hundred interpreters starting beside it kept it
    from listening for 30 s, and its robots gave up on it); a world that exits is its supervisor's to restart,
    and one that is slow its robots' to wait for: neither is an error."""
    import time

    from swarm.endpoints import free_port
    from swarm.launcher import _until_listening

    port = free_port()
    sup = Supervisor(tmp_path / "logs", RestartPolicy())
    late = sup.spawn("world", [sys.executable, "-c",  # listens 0.5 s after it starts: long past a first try
                               "import socket, time; time.sleep(0.5); s = socket.socket(); "
                               f"s.bind(('127.0.0.1', {port})); s.listen(); time.sleep(60)"])
    failing = sup.spawn("world2", [sys.executable, "-c", "raise SystemExit(1)"])
    silent = sup.spawn("world3", [sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert _until_listening(late, (f"tcp/127.0.0.1:{port}",), 30.0)  # 30: an interpreter's start on a busy host
        begun = time.monotonic()
        assert not _until_listening(failing, ("tcp/127.0.0.1:1",), 30.0)
        assert time.monotonic() - begun < 20.0  # at its exit (an interpreter's start), not after the 30 s
        begun = time.monotonic()
        assert not _until_listening(silent, (f"tcp/127.0.0.1:{free_port()}",), 1.0)
        assert time.monotonic() - begun >= 1.0
    finally:
        sup.stop_all()
