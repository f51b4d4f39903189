"""`swarm watch` live: stop signals, --seconds and --interval, hostile frames, a view that fits its terminal,
and a run followed to the port its resume listens on."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from procs import free_port
from watch_helpers import QUICK, frame, run_folder, watch, watch_argv, world_frames

from swarm import wire
from swarm.recorder import write_json_atomic
from swarm.transport import MemoryBus, MemoryTransport
from swarm.watch import Watcher


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_ends_a_live_watch_at_once_with_status_0_and_no_traceback(sig: signal.Signals) -> None:
    """SIGTERM (kill, systemd, `timeout`) and SIGHUP (a closed terminal) killed watch outright (status -15, -1):
    its session was never closed and its caller saw a death by signal. Now both end it as Ctrl-C does."""
    port = free_port()
    with world_frames(port):
        proc = subprocess.Popen(watch_argv("-e", f"tcp/127.0.0.1:{port}", "--interval", "0.2"), text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                # a test run in the background would hand down SIGINT ignored, as a shell does
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            assert proc.stdout is not None
            deadline = time.monotonic() + QUICK
            while "tick 10/1000000" not in proc.stdout.readline():  # a view drawn: it is in its loop, linked
                assert time.monotonic() < deadline and proc.poll() is None, "watch drew no view"
            sent = time.monotonic()
            proc.send_signal(sig)
            out, err = proc.communicate(timeout=QUICK)
        finally:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, (proc.returncode, err)
    assert "Traceback" not in err and err == "", err
    assert time.monotonic() - sent < 10  # s: it closes one Zenoh session (~0.1 s); a hang runs to QUICK


def test_seconds_ends_a_watch_whose_interval_is_longer_and_an_absurd_interval_is_one_line() -> None:
    """--interval 1000 --seconds 2 slept the whole 1000 s before it looked at the clock; --interval 1e300 died in
    time.sleep with a traceback; --interval 1e-7 spun a core redrawing."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing there: the watch waits, which is what --seconds bounds
    began = time.monotonic()
    r = watch("-e", endpoint, "--interval", "1000", "--seconds", "2")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert time.monotonic() - began < 20  # s: 2 and a Python start with a Zenoh session; the old sleep took 1000
    r = watch("-e", endpoint, "--interval", "1e300")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "argument --interval: 1e300 is above 3600 s" in r.stderr
    r = watch("-e", endpoint, "--interval", "1e-7")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "argument --interval: 1e-7 is below 0.05 s" in r.stderr


def test_a_frame_with_an_empty_array_of_a_huge_dimension_is_counted_not_a_traceback() -> None:
    """pos of shape [0, 2**62] passed the wire's item count and numpy's reshape raised a ValueError on Zenoh's
    receive thread: a traceback on watch's terminal for each such frame, and none counted as dropped."""
    empty = {"dtype": "<f8", "shape": [0, 2**62], "data": b""}
    bad = msgpack.packb({**msgpack.unpackb(wire.encode_world(frame()), raw=False), "robots": [], "pos": empty,
                         "active": {"dtype": "|b1", "shape": [0], "data": b""}}, use_bin_type=True)
    port = free_port()
    with world_frames(port, payloads=[wire.encode_world(frame()), bad]):
        # s: 40 frames at FRAME_EVERY (about 20 of them bad) once linked, in about 1 s
        r = watch("-e", f"tcp/127.0.0.1:{port}", "--interval", "0.5", "--seconds", "5")
    assert r.returncode == 0 and "Traceback" not in r.stderr and "ValueError" not in r.stderr, r.stderr
    assert "payloads dropped" in r.stdout.split("\n\n")[-2].splitlines()[0]  # the last view's header counts them


@pytest.mark.parametrize(("columns", "lines"), [(80, 24), (40, 20)])
def test_a_live_view_on_a_terminal_fits_it_header_first(columns: int, lines: int) -> None:
    """Drawn whole, a 20-robot view of the default 44 x 36 arena is 40 lines and more: each redraw on a 24-line
    terminal scrolled the header (tick, dirt, robots, species) off the screen, and on a 40-column one every arena
    row wrapped in two. Now the arena is scaled down and the table cut to what the terminal holds."""
    import fcntl
    import pty
    import struct
    import termios

    port = free_port()
    robots = 20
    big = wire.WorldFrame(tick=10, steps=10**6, total_dirt=5e4, cells=44 * 36, width=44, height=36,
                          robots=[wire.robot_id(i, robots) for i in range(robots)],
                          pos=np.column_stack([np.linspace(0.5, 43.5, robots), np.linspace(0.5, 35.5, robots)]),
                          active=np.ones(robots, dtype=bool))
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", lines, columns, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}  # the terminal's own size
    with world_frames(port, payloads=[wire.encode_world(big)], reports=robots):
        # s: a session links in ~1 s, and a view is drawn each --interval after
        proc = subprocess.Popen(watch_argv("-e", f"tcp/127.0.0.1:{port}", "--interval", "0.2", "--seconds", "4"),
                                stdout=slave, stderr=subprocess.PIPE, text=True, env=env)
        os.close(slave)
        shown = b""
        try:
            while True:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: the watch closed its end
                    break
                if not chunk:
                    break
                shown += chunk
            proc.wait(timeout=QUICK)
        finally:
            proc.kill()
            proc.wait()
            os.close(master)
    assert proc.returncode == 0
    views = shown.decode().replace("\r\n", "\n").split("\x1b[H\x1b[2J")
    view = [v for v in views if "tick 10/1000000" in v][-1].rstrip("\n").split("\n")
    assert view[0].startswith("swarm default  lockstep  tick 10/1000000")
    taken = sum(max(1, -(-len(line) // columns)) for line in view)  # a line longer than the terminal wraps
    assert taken <= lines - 1, (taken, view)  # and the cursor's line: the header stays on the screen
    arena = [line for line in view if line[:1] in "+|"]
    assert arena and all(len(line) <= columns for line in arena)
    assert view[-1].startswith("... and ") and view[-1].endswith(" robots more")  # the rows it has no room for


def test_a_view_for_no_terminal_says_how_many_robots_its_table_leaves_out() -> None:
    """--once and a pipe get MAX_TABLE robots' rows: a 50-robot swarm's view showed 40 and no word of the rest."""
    from swarm.watch import MAX_TABLE

    bus = MemoryBus()
    watcher, world = Watcher(MemoryTransport(bus), "default"), MemoryTransport(bus)
    keys = wire.Keys("default")
    world.put(keys.observe_world, wire.encode_world(frame(robots=50)))
    for i in range(50):
        rid = wire.robot_id(i, 50)
        world.put(keys.observe_robot(rid), wire.encode_status(wire.Status(
            robot=rid, tick=9, utility=1.0, energy=300.0, generation=1, tool=1, deaths=0, embryo_updates=0,
            genome=np.zeros(88))))
    lines = watcher.render().splitlines()
    assert sum(line.startswith("r") and line[1:3].isdigit() for line in lines) == MAX_TABLE
    assert lines[-1] == f"... and {50 - MAX_TABLE} robots more"
    watcher.close()


def test_a_frame_past_the_runs_steps_does_not_end_the_watch_as_finished() -> None:
    """Anyone may put on the observer key: one frame of tick 200 of 100 ended a live watch with "the world
    finished its run at tick 200" (with --run: "the run in X/ finished", of a run still going). It is dropped."""
    port = free_port()
    with world_frames(port, payloads=[wire.encode_world(frame()), wire.encode_world(frame(tick=200, steps=100))]):
        # s: about 30 frames at FRAME_EVERY, half of them past their steps, once linked in about 1 s
        r = watch("-e", f"tcp/127.0.0.1:{port}", "--interval", "0.5", "--seconds", "4")
    assert r.returncode == 0 and "finished" not in r.stdout, r.stdout[-500:]
    assert "tick 200/100" not in r.stdout and "payloads dropped" in r.stdout.split("\n\n")[-2]


def test_a_watch_follows_its_run_to_the_port_a_resume_of_it_listens_on(tmp_path: Path) -> None:
    """`swarm run --resume` (or a new run into the folder) listens on a free port of its own and writes it in its
    processes file once its processes are up: a watch started on the stopped run, or on the old processes file
    in the moment before, dialled the old port and waited there for ever (here: to --seconds, status 1)."""
    folder = run_folder(tmp_path / "resumed")  # the stopped run's file: nothing listens on its port
    port = free_port()
    proc = subprocess.Popen(watch_argv("--run", str(folder), "--once", "--interval", "0.2", "--seconds", "30"),
                            text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stderr is not None
        assert "watching the run in" in proc.stderr.readline()  # it dials the old port
        with world_frames(port):  # the resumed run, on its own port, written in the file as a run writes it
            info = json.loads((folder / "processes.json").read_text())
            write_json_atomic(folder / "processes.json", {**info, "endpoint": f"tcp/127.0.0.1:{port}"})
            out, err = proc.communicate(timeout=QUICK)  # s: --seconds is 30, so a watch that stays never ends early
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, err
    assert f"now listens on tcp/127.0.0.1:{port}: watching it there" in err
    assert out.startswith("swarm default  lockstep  tick 10/1000000")
