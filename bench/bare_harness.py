"""A bare Zenoh lockstep harness with the runtime's message pattern and no algorithm.

One world process and N robot processes, each its own Zenoh session through swarm's transport and
the same bridges as the runtime: a robot answers a frame on Zenoh's receive thread (or queues it
for a frame thread when one is in hand); the world takes acts on Zenoh's threads and its asyncio
loop is woken once a tick. Per tick the world puts one sense-sized
payload on each robot's sense key, each robot puts an act-sized payload back, and the world waits
for all N. `python bench/bare_harness.py --robots 20 --ticks 2000 [--router]` prints steps per second.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from swarm import wire
from swarm.launcher import free_port
from swarm.supervisor import Supervisor
from swarm.transport import ThreadInbox
from swarm.zenoh_transport import ZenohTransport, add_zenoh_arguments, config_from_args, tune_runtime

SENSE = wire.encode_sense(wire.Sense("r00", 0, 10.0, 10.0, 0.5, (0, 1, 0, 2), 40.0, False, 0, 30.0, []))
ACT = wire.encode_act(wire.Act("r00", 0, 0.25, 1))


def robot(args) -> None:
    """Takes frames as the runtime's robots do: on the receive thread when none is in hand, else
    queued for a frame thread, in order."""
    stop = threading.Event()
    inbox = ThreadInbox(16)
    turn = threading.Lock()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: (stop.set(), inbox.push_threadsafe(None)))
    t = ZenohTransport(config_from_args(args))
    keys = wire.Keys("bench")
    put = t.publisher(keys.act(args.id))

    def on_sense(key: str, payload: bytes) -> None:
        if turn.acquire(blocking=False):
            try:
                if not inbox.items:
                    put(ACT)
                    return
            finally:
                turn.release()
        inbox.push_threadsafe(payload)

    # keep every handle: Zenoh undeclares an entity whose Python object is collected
    handles = [t.subscribe(keys.sense(args.id), on_sense), t.token(keys.alive_robot(args.id))]

    def frames() -> None:
        while True:
            inbox.wait()
            with turn:
                if inbox.pop() is None:
                    return
                put(ACT)

    thread = threading.Thread(target=frames, daemon=True)
    thread.start()
    try:
        while not stop.is_set():  # the main thread only waits for a signal, as a robot's loop mostly does
            stop.wait(0.5)
    finally:
        inbox.push_threadsafe(None)
        thread.join()
        for h in handles:
            h.close()
        t.close()


async def world(args) -> dict:
    loop = asyncio.get_running_loop()
    t = ZenohTransport(config_from_args(args))
    keys = wire.Keys("bench")
    ids = [wire.robot_id(i, args.robots) for i in range(args.robots)]
    present: set[str] = set()
    pending: set[str] = set()
    lock = threading.Lock()
    all_in = asyncio.Event()

    def on_act(key: str, payload: bytes) -> None:  # on a receive thread, as the runtime's world takes acts
        rid = keys.robot_of(key)
        with lock:
            if rid in pending:
                pending.discard(rid)
                if not pending:
                    loop.call_soon_threadsafe(all_in.set)

    handles = [  # kept: Zenoh undeclares an entity whose Python object is collected
        t.liveliness(keys.alive_robots, lambda k, alive: loop.call_soon_threadsafe(present.add, keys.robot_of(k))),
        t.subscribe(keys.all_acts, on_act),
    ]
    pubs = [t.publisher(keys.sense(r)) for r in ids]
    try:
        while len(present) < len(ids):
            await asyncio.sleep(0.05)

        async def tick() -> None:
            with lock:
                pending.update(ids)
                all_in.clear()
            for p in pubs:
                p(SENSE)
            await asyncio.wait_for(all_in.wait(), 10.0)

        for _ in range(100):  # warm up the links
            await tick()
        start = time.perf_counter()
        for _ in range(args.ticks):
            await tick()
        elapsed = time.perf_counter() - start
        return {"robots": args.robots, "ticks": args.ticks, "steps_per_second": args.ticks / elapsed}
    finally:
        for h in handles:
            h.close()
        t.close()


def measure(robots: int, ticks: int, router: bool = False) -> dict:
    """Spawn the bare world and robots (a peer mesh, or all clients of one local router), return
    the world's figures."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    here = os.path.abspath(__file__)
    sup = Supervisor(logs=Path(os.environ.get("TMPDIR", "/tmp")) / f"bare-{port}")
    try:
        if router:  # as `swarm run --router`: the router listens, everyone else dials it
            sup.spawn("router", [sys.executable, "-m", "swarm.cli", "router", "--listen", endpoint])
            world_net = ["--mode", "client", "-e", endpoint]
        else:
            world_net = ["-l", endpoint]
        robot_net = ["--mode", "client", "-e", endpoint] if router else ["-e", endpoint]
        for i in range(robots):
            sup.spawn(f"r{i}", [sys.executable, here, "robot", "--id", wire.robot_id(i, robots), *robot_net])
        out = subprocess.run([sys.executable, here, "world", "--robots", str(robots), "--ticks", str(ticks),
                              *world_net], capture_output=True, text=True, timeout=120 + ticks)
        if out.returncode != 0:
            raise RuntimeError(out.stderr[-2000:])
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        sup.stop_all()


def main() -> int:
    tune_runtime()
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("role", nargs="?", choices=["world", "robot", "bench"], default="bench")
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--ticks", type=int, default=2000)
    p.add_argument("--id", default="r00")
    p.add_argument("--router", action="store_true", help="bench: all processes clients of one local router")
    add_zenoh_arguments(p)
    args = p.parse_args()
    if args.role == "robot":
        robot(args)
    elif args.role == "world":
        print(json.dumps(asyncio.run(world(args))))
    else:
        print(json.dumps(measure(args.robots, args.ticks, args.router)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
