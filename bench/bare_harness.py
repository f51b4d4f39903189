"""A bare Zenoh lockstep harness with the runtime's message pattern and no algorithm.

One world process and N robot processes, each its own Zenoh session through swarm's transport and
the same bridges as the runtime: a robot answers a frame on Zenoh's receive thread (or queues it
for a frame thread when one is in hand); the world takes acts on Zenoh's threads and its asyncio
loop is woken once a tick. Per tick the world puts one sense-sized
payload on each robot's sense key, each robot puts an act-sized payload back, and the world waits
for all N. `python bench/bare_harness.py --robots 20 --ticks 2000 [--router]` prints steps per second.

`--work` switches the runtime robot's own work on, rung by rung, to see what each part costs in
place (bench/bench_ladder.py runs the whole ladder): `decode` its frame, step its `brain` (the
runtime's Brains, fed the frame), encode its own `act`, `save` its brain state every 50 ticks as a
robot does. With `--real-world` (needs `act`), the world is the runtime's `swarm world` process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from swarm import wire
from swarm.endpoints import HeldPorts, Network, accepts_tcp, free_port
from swarm.supervisor import Supervisor
from swarm.transport import ThreadInbox
from swarm.zenoh_config import add_zenoh_arguments, config_from_args, tune_runtime
from swarm.zenoh_transport import ZenohTransport

WORK = ("none", "decode", "brain", "act", "save")  # each rung does the work of the rungs before it too
SWARM = "bench"
DEADLINE = 2.0  # s the bare world waits for a tick's acts: `swarm world --deadline`'s default
SENSE = wire.encode_sense(wire.Sense("r00", 0, 10.0, 10.0, 0.5, (0, 1, 0, 2), 40.0, False, 0, 30.0, []))
ACT = wire.encode_act(wire.Act("r00", 0, 0.25, 1))


def clean_spec(robots: int, ticks: int, seed: int = 1):
    """The benchmarks' run: the clean scenario with `robots` robots and its default brain (as `swarm run`)."""
    from swarm.params import BrainParams
    from swarm.runconfig import RunSpec
    from worldsim.scenario import load_scenario

    scenario = load_scenario("clean").with_overrides(robots=robots)
    return RunSpec(scenario, BrainParams.from_dict(scenario.brain), seed, ticks)


def median_run(runs: list, key=None):
    """The median of a benchmark's runs (the upper one of an even count): a run that happened."""
    return sorted(runs, key=key)[len(runs) // 2]


def robot_work(rid: str, work: str, put, state_dir: Path):
    """What a robot does with one frame at `--work` rung `work` and every rung before it."""
    level = WORK.index(work)
    if level == 0:
        return lambda payload: put(ACT)
    from swarm.brain import Body, Brains
    from swarm.persist import StateSlots

    index = wire.robot_index(rid)
    spec = clean_spec(1, 1)  # the benchmarks' brain and body
    brains = Brains([index], spec.params, Body.of(spec.scenario), seed=1)
    stagger = index * 7 % 50  # as the runtime's robots: not all on one tick
    frames = [0]
    slots = StateSlots(state_dir, rid)  # as the runtime's robots save

    def work(payload: bytes) -> None:
        f = wire.decode_sense(payload)
        frames[0] += 1
        n = frames[0]  # the bare world's frame is always tick 0: the brain gets a ticking clock
        turn, tool = brains.advance_one(n, f.x, f.y, f.heading, f.quadrants, f.dirt_here, f.collision, f.zone,
                                        f.reward) if level >= WORK.index("brain") else (0.25, 1)
        put(wire.encode_act(wire.Act(rid, f.tick, turn, tool)) if level >= WORK.index("act") else ACT)
        if level >= WORK.index("save") and (n + stagger) % 50 == 0:
            slots.save(brains.state())

    return work


def robot(args) -> None:
    """Takes frames as the runtime's robots do: on the receive thread when none is in hand, else
    queued for a frame thread, in order."""
    stop = threading.Event()
    inbox = ThreadInbox(16)
    turn = threading.Lock()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: (stop.set(), inbox.push_threadsafe(None)))
    t = ZenohTransport(config_from_args(args))
    keys = wire.Keys(SWARM)
    work = robot_work(args.id, args.work, t.publisher(keys.act(args.id)),
                      Path(os.environ.get("TMPDIR", "/tmp")))

    def on_sense(key: str, payload: bytes) -> None:
        if turn.acquire(blocking=False):
            try:
                if not inbox.items:
                    work(payload)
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
                payload = inbox.pop()
                if payload is None:
                    return
                work(payload)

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
    keys = wire.Keys(SWARM)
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

        given_up = [0]

        async def tick() -> None:
            with lock:
                pending.update(ids)
                all_in.clear()
            for p in pubs:
                p(SENSE)
            try:  # as the runtime's world: a lost frame or act costs one deadline, and is counted, not fatal
                await asyncio.wait_for(all_in.wait(), DEADLINE)
            except TimeoutError:
                given_up[0] += 1

        for _ in range(100):  # warm up the links
            await tick()
        start = time.perf_counter()
        for _ in range(args.ticks):
            await tick()
        elapsed = time.perf_counter() - start
        return {"robots": args.robots, "ticks": args.ticks, "steps_per_second": args.ticks / elapsed,
                "ticks_given_up": given_up[0]}
    finally:
        for h in handles:
            h.close()
        t.close()


def measure(robots: int, ticks: int, router: bool = False, work: str = "none", real_world: bool = False) -> dict:
    """Spawn the bare world (or the runtime's, with `real_world`) and robots doing `work` (a peer
    mesh, or all clients of one local router); return the world's figures."""
    if real_world and WORK.index(work) < WORK.index("act"):
        raise ValueError("the runtime's world takes only acts for its own ticks: use --work act or save")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    here = os.path.abspath(__file__)
    scratch = Path(os.environ.get("TMPDIR", "/tmp")) / f"bare-{port}"
    sup = Supervisor(logs=scratch / "logs")
    mesh = HeldPorts()
    try:
        if router:  # as `swarm run --router`: the router listens, everyone else dials it
            sup.spawn("router", [sys.executable, "-m", "swarm.cli", "router", "--listen", endpoint])
            # its clients fail to open a session with no router to dial (the world is not restarted): as swarm run
            # --router does, wait for it to listen (it takes ~0.5 s; 10 s covers a loaded machine)
            listening_by = time.monotonic() + 10.0
            while not accepts_tcp([endpoint], 0.2) and time.monotonic() < listening_by:
                time.sleep(0.02)
            world_net = ["--mode", "client", "-e", endpoint]
        else:  # as `swarm run`'s own mesh: each robot dials the world and the robots before it, none by gossip
            net = Network(world_listen=(endpoint,)).resolved()
            mesh = net.own_mesh(robots)
            world_net = net.world_flags(own_mesh=True)
        for i in range(robots):
            robot_net = ["--mode", "client", "-e", endpoint] if router else net.robot_flags(mesh.ports, i)
            sup.spawn(f"r{i}", [sys.executable, here, "robot", "--id", wire.robot_id(i, robots), "--work", work,
                                *robot_net], env={**os.environ, "TMPDIR": str(scratch)})
        if real_world:
            config = _run_config(scratch, robots, ticks)
            world = [sys.executable, "-m", "swarm.cli", "world", "--run-config", str(config),
                     "--out", str(scratch / "world"), "--swarm", SWARM]
        else:
            world = [sys.executable, here, "world", "--robots", str(robots), "--ticks", str(ticks)]
        out = subprocess.run([*world, *world_net], capture_output=True, text=True, timeout=120 + ticks)
        if out.returncode != 0:
            raise RuntimeError(f"{out.stderr[-2000:]}\n(the processes' logs are in {scratch / 'logs'})")
        figures = json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        sup.stop_all()
        mesh.close()
    shutil.rmtree(scratch, ignore_errors=True)  # kept only when the run failed
    return figures


def _run_config(folder: Path, robots: int, ticks: int) -> Path:
    spec = clean_spec(robots, ticks)
    path = folder / "run_config.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(spec.to_config("distributed", swarm=SWARM)))
    return path


def main() -> int:
    tune_runtime()
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("role", nargs="?", choices=["world", "robot", "bench"], default="bench")
    p.add_argument("--robots", type=int, default=20)
    p.add_argument("--ticks", type=int, default=2000)
    p.add_argument("--id", default="r00")
    p.add_argument("--router", action="store_true", help="bench: all processes clients of one local router")
    p.add_argument("--work", choices=WORK, default="none", help="the robot's own work to do per frame (cumulative)")
    p.add_argument("--real-world", action="store_true", help="bench: the runtime's world process (needs --work act)")
    add_zenoh_arguments(p)
    args = p.parse_args()
    if args.role == "robot":
        robot(args)
    elif args.role == "world":
        print(json.dumps(asyncio.run(world(args))))
    else:
        try:
            print(json.dumps(measure(args.robots, args.ticks, args.router, args.work, args.real_world)))
        except ValueError as exc:
            p.error(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
