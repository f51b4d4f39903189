"""Stand-ins the `swarm watch` tests share: a run folder, a watch process, a world that puts frames."""


import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from procs import free_port

from swarm import wire
from swarm.world_files import DONE

QUICK = 60  # s a watch that should end on its own gets before the test calls it hung
FRAME_EVERY = 0.1  # s between a stand-in world's frames: a ticking world's, every 10 ticks at ~100 ticks/s


def run_folder(folder: Path, finished_at: int | None = None, exist_ok: bool = False) -> Path:
    """A `swarm run` output folder as watch reads it; with `finished_at`, one whose world reached its end."""
    folder.mkdir(parents=True, exist_ok=exist_ok)
    (folder / "processes.json").write_text(json.dumps({"endpoint": f"tcp/127.0.0.1:{free_port()}",
                                                       "swarm": "default", "pids": {}}))
    if finished_at is not None:
        (folder / DONE).write_text(json.dumps({"run": "0123456789abcdef", "final_tick": finished_at}))
        (folder / "summary.json").write_text(json.dumps({"final_tick": finished_at}))
    return folder


def watch_argv(*args: str, once_wait: float | None = None) -> list[str]:
    """`swarm watch ARGS` as a command; `once_wait` stands in for ONCE_WAIT, to test it in seconds."""
    code = "import sys; import swarm.watch; from swarm.cli import main\n"
    if once_wait is not None:
        code += f"swarm.watch.ONCE_WAIT = {once_wait}\n"
    code += "sys.exit(main(sys.argv[1:]))"
    return [sys.executable, "-c", code, "watch", *args]


def watch(*args: str, cwd: Path | None = None, once_wait: float | None = None
          ) -> subprocess.CompletedProcess[str]:
    """`swarm watch ARGS` as a real process, run to its end."""
    return subprocess.run(watch_argv(*args, once_wait=once_wait), capture_output=True, text=True, timeout=QUICK,
                          cwd=cwd)


def frame(tick: int = 10, steps: int = 10**6, robots: int = 1) -> wire.WorldFrame:
    return wire.WorldFrame(tick=tick, steps=steps, total_dirt=5.0, cells=4, width=2, height=2,
                           robots=[wire.robot_id(i, robots) for i in range(robots)],
                           pos=np.full((robots, 2), 0.5), active=np.ones(robots, dtype=bool))


@contextmanager
def world_frames(port: int, swarm: str = "default", payloads: list[bytes] | None = None,
                 reports: int = 0) -> Iterator[None]:
    """A stand-in world on a real Zenoh session listening on `port`: it puts a world frame (or each of
    `payloads` in turn, round and round) on `swarm`'s observer key every FRAME_EVERY until the block ends,
    each time with a report of each of its first `reports` robots."""
    import zenoh

    from swarm.zenoh_transport import ZenohTransport

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    transport = ZenohTransport(conf)
    keys = wire.Keys(swarm)
    put = transport.publisher(keys.observe_world)
    stop = threading.Event()
    sent = payloads or [wire.encode_world(frame())]
    ids = [wire.robot_id(i, reports) for i in range(reports)]
    rows = [(keys.observe_robot(rid), wire.encode_status(wire.Status(
        robot=rid, tick=9, utility=1.0, energy=300.0, generation=1, tool=1, deaths=0, embryo_updates=0,
        genome=np.zeros(88)))) for rid in ids]

    def go() -> None:
        i = 0
        while not stop.wait(FRAME_EVERY):
            put(sent[i % len(sent)])
            for key, row in rows:
                transport.put(key, row)
            i += 1

    thread = threading.Thread(target=go, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        transport.close()
