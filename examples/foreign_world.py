"""A lockstep world simulator written from docs/protocol.md alone (no import of this package).

A rectangular arena of `width` x `height` cells whose dirt grows as
`d_max * (1 - exp(-(age / tau_c)^2))` and is cleaned when a robot enters a cell; bodies are discs
moving `speed` cells a tick along their heading, turned by each act's `turn` (clipped to
+-omega_max). Every parameter comes from the run's config.json (`--run-config`), which is also served
on the `run` queryable so that native robots started with that config accept this world.

    python examples/foreign_world.py --run-config runs/x/config.json --swarm fw -l tcp/127.0.0.1:7560
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import threading
import time
from typing import Any

import msgpack
import numpy as np
import zenoh


def pack(t: str, **fields: Any) -> bytes:
    return msgpack.packb({"v": 1, "t": t, **fields}, use_bin_type=True)


def array(a: np.ndarray, dtype: str) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def is_num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def maps_ok(x: Any) -> bool:
    """Every map holds at most 256 entries keyed by str or bin (protocol.md, Conventions)."""
    if isinstance(x, dict):
        return len(x) <= 256 and all(isinstance(k, (str, bytes)) and maps_ok(v) for k, v in x.items())
    return all(maps_ok(v) for v in x) if isinstance(x, list) else True


def decode(raw: bytes, t: str) -> dict[str, Any] | None:
    """The payload map if it is within the cap, version 1 and of type t, else None."""
    if len(raw) > 64 * 1024:
        return None
    try:
        m = msgpack.unpackb(raw, raw=False, strict_map_key=False)
    except Exception:
        return None
    ok = isinstance(m, dict) and maps_ok(m) and type(m.get("v")) is int and m["v"] == 1 and m.get("t") == t
    return m if ok else None


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def run_id(cfg: dict[str, Any]) -> str:
    """protocol.md, Writing a robot: SHA-256 of json.dumps of these five, sorted keys, 16 hex digits."""
    spec = {k: cfg[k] for k in ("seed", "steps", "scenario", "brain", "trace_version")}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]


class World:
    def __init__(self, args: argparse.Namespace) -> None:
        with open(args.run_config) as f:
            self.config_text = f.read()
        cfg = json.loads(self.config_text)
        sc = cfg["scenario"]
        self.cfg, self.args, self.run_id = cfg, args, run_id(cfg)
        if self.run_id != cfg.get("run_id"):
            print(f"world: config.json says run_id {cfg.get('run_id')}, its fields hash to {self.run_id}", flush=True)
        self.steps: int = int(cfg["steps"])  # exactly the run's: robots treat a save at steps-1 as the end
        self.w, self.h = int(sc["width"]), int(sc["height"])
        self.speed, self.omega = float(sc["speed"]), float(sc["omega_max"])
        self.radius, self.meet = float(sc["radius"]), float(sc["meet_range"])
        self.sense = float(sc["sense_range"])
        self.d_max, self.tau_c = float(sc["d_max"]), float(sc["tau_c"])
        n = int(cfg["robots"])
        digits = max(2, len(str(n - 1)))
        self.ids = [f"r{i:0{digits}d}" for i in range(n)]
        self.index = {r: i for i, r in enumerate(self.ids)}
        rng = np.random.default_rng(args.seed if args.seed is not None else cfg["seed"])
        self.last_clean = -rng.integers(0, int(sc["initial_age_max"]) + 1, self.w * self.h)
        cells = rng.choice(self.w * self.h, n, replace=False)
        self.pos = np.stack([cells % self.w + 0.5, cells // self.w + 0.5], axis=1).astype(float)
        self.heading = rng.uniform(-math.pi, math.pi, n)
        self.tool = np.ones(n, dtype=int)
        self.collision = np.zeros(n, dtype=bool)
        self.reward = np.zeros(n)
        self.seen_dirt = np.zeros(n)
        self.met: list[list[str]] = [[] for _ in range(n)]
        self.live: set[int] = set()
        self.tick = -1
        self.acts: dict[int, tuple[float, int]] = {}
        self.cond = threading.Condition()
        self.entities: list[Any] = []  # declared on the session, held until it closes
        self.c = dict.fromkeys(["frames_sent", "acts", "acts_late", "acts_missing", "acts_rejected",
                                "acts_duplicate", "acts_unknown_robot", "tokens_unknown_robot",
                                "robots_joined", "robots_left", "ticks_held", "observe_sent",
                                "run_queries", "checkpoints"], 0)
        for i in range(n):
            self.seen_dirt[i] = self.dirt(self.cell(i), 0)

    # ---- physics --------------------------------------------------------------------------
    def cell(self, i: int) -> int:
        x, y = self.pos[i]
        return min(int(y), self.h - 1) * self.w + min(int(x), self.w - 1)

    def dirt(self, cell: int, now: int) -> float:
        age = now - int(self.last_clean[cell])
        return self.d_max * -math.expm1(-((age / self.tau_c) ** 2))

    def total_dirt(self, now: int) -> float:
        age = (now - self.last_clean).astype(float)
        return float(np.sum(self.d_max * -np.expm1(-((age / self.tau_c) ** 2))))

    def quadrants(self, i: int, live: set[int]) -> list[int]:
        q = [0, 0, 0, 0]
        for j in live:
            dx, dy = self.pos[j] - self.pos[i]
            if j == i or dx * dx + dy * dy > self.sense * self.sense:
                continue
            rel = wrap(math.atan2(dy, dx) - self.heading[i])   # (-pi, pi], 0 straight ahead
            q[0 if 0 <= rel < math.pi / 2 else 1 if rel >= math.pi / 2 else 2 if rel < -math.pi / 2 else 3] += 1
        return q

    def advance(self, t: int, acts: dict[int, tuple[float, int]]) -> None:
        """Move every live body by its act (turn 0 and its last tool without one), clean, meet."""
        before = self.pos.copy()
        prop = self.pos.copy()
        movers = sorted(self.live)
        for i in movers:
            turn, tool = acts.get(i, (0.0, int(self.tool[i])))
            self.tool[i] = tool
            self.heading[i] = wrap(self.heading[i] + max(-self.omega, min(self.omega, turn)))
            prop[i] = self.pos[i] + self.speed * np.array([math.cos(self.heading[i]), math.sin(self.heading[i])])
        min_d2 = (2 * self.radius) ** 2
        for i in movers:   # refused: leaving the arena, or within 2 radii of a body's current or proposed spot
            live = [j for j in movers if j != i]  # a parked body is no obstacle
            others = np.concatenate([self.pos[live], prop[live]])
            r = self.radius  # the body's edge stays inside the arena
            inside = r <= prop[i, 0] <= self.w - r and r <= prop[i, 1] <= self.h - r
            self.collision[i] = not (inside and np.all(np.sum((others - prop[i]) ** 2, axis=1) >= min_d2))
        old_cells = {i: self.cell(i) for i in movers}
        for i in movers:
            if not self.collision[i]:
                self.pos[i] = prop[i]
        self.reward[:] = 0.0
        for i in movers:  # the dirt of each cell entered, before this move's cleaning
            self.seen_dirt[i] = self.dirt(self.cell(i), t + 1)
        cleaned: set[int] = set()
        for i in movers:
            c = self.cell(i)
            if c != old_cells[i] and c not in cleaned:   # the lowest index entering a cell cleans it
                self.reward[i] = self.seen_dirt[i]
                self.last_clean[c] = t + 1
                cleaned.add(c)
        self.met = self.meetings(before, self.live)

    def meetings(self, before: np.ndarray | None, live: set[int]) -> list[list[str]]:
        """Each live robot's `met`: the live robots that came within meeting range on this move (an event),
        from apart at `before` (None: all apart, as at tick 0)."""
        r2 = self.meet * self.meet
        d2_now = np.sum((self.pos[:, None, :] - self.pos[None, :, :]) ** 2, axis=2)
        came = d2_now <= r2
        if before is not None:
            came &= np.sum((before[:, None, :] - before[None, :, :]) ** 2, axis=2) > r2
        order = sorted(live)
        return [[self.ids[j] for j in order if i in live and j != i and came[i, j]] for i in range(len(self.ids))]

    # ---- wire -----------------------------------------------------------------------------
    def on_run(self, query: zenoh.Query) -> None:
        with self.cond:
            self.c["run_queries"] += 1
        query.reply(query.key_expr, pack("run", run_id=self.run_id, config=self.config_text))

    def on_token(self, sample: zenoh.Sample) -> None:
        rid = str(sample.key_expr).rsplit("/", 1)[-1]
        i = self.index.get(rid)
        if i is None:
            with self.cond:
                self.c["tokens_unknown_robot"] += sample.kind == zenoh.SampleKind.PUT   # once, when it appears
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT and i not in self.live:
                self.live.add(i)
                self.c["robots_joined"] += 1
                print(f"world: {rid} joined at tick {self.tick}", flush=True)
            elif sample.kind == zenoh.SampleKind.DELETE and i in self.live:
                self.live.discard(i)   # parked: no more frames, no waiting for it
                self.c["robots_left"] += 1
                print(f"world: {rid} left at tick {self.tick}", flush=True)
            self.cond.notify_all()

    def on_act(self, sample: zenoh.Sample) -> None:
        rid = str(sample.key_expr).split("/")[-2]
        m = decode(sample.payload.to_bytes(), "act") or {}
        ok = (m.get("robot") == rid and type(m.get("tick")) is int and m["tick"] >= 0 and is_num(m.get("turn"))
              and -10 <= m["turn"] <= 10 and type(m.get("tool")) is int and m["tool"] in (1, 2))
        with self.cond:
            if rid not in self.index:
                self.c["acts_unknown_robot"] += 1
            elif not ok or m["tick"] > self.tick:   # malformed, or a tick never sent
                self.c["acts_rejected"] += 1
            elif m["tick"] < self.tick:
                self.c["acts_late"] += 1
            elif self.index[rid] in self.acts:
                self.c["acts_duplicate"] += 1
            else:
                self.acts[self.index[rid]] = (float(m["turn"]), m["tool"])
                self.c["acts"] += 1
                self.cond.notify_all()

    def observe(self, s: zenoh.Session, prefix: str, ticks_run: int) -> None:
        active = np.array([i in self.live for i in range(len(self.ids))], dtype=bool)
        s.put(f"{prefix}/observe/world", pack(
            "world", tick=ticks_run, steps=self.steps, total_dirt=self.total_dirt(ticks_run),
            cells=self.w * self.h, width=self.w, height=self.h, robots=self.ids,
            pos=array(self.pos, "<f8"), active=array(active, "|b1"), dirt_sweep=None, dirt_vacuum=None,
            mode="lockstep"))
        self.c["observe_sent"] += 1

    def run(self) -> int:
        a, p = self.args, f"asico/{self.args.swarm}"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps(a.listen))
        conf.insert_json5("connect/endpoints", json.dumps(a.connect or []))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/shared_memory/enabled", "false")
        conf.insert_json5("scouting/gossip/autoconnect_strategy",  # one of two peers dials the other
                          '{peer: {to_router: "always", to_peer: "greater-zid"}}')
        s = zenoh.open(conf)
        self.entities = [s.declare_queryable(f"{p}/run", self.on_run),  # before the token
                         s.declare_subscriber(f"{p}/robot/*/act", self.on_act),
                         s.liveliness().declare_subscriber(f"{p}/alive/robot/*", self.on_token, history=True)]
        token = s.liveliness().declare_token(f"{p}/alive/world")
        t_wait = time.monotonic() + a.start_timeout
        with self.cond:
            while len(self.live) < len(self.ids) and time.monotonic() < t_wait:
                self.cond.wait(0.1)
        print(f"world: {len(self.live)}/{len(self.ids)} robots, start", flush=True)
        s.put(f"{p}/control", pack("control", cmd="start", tick=0))
        with self.cond:
            self.met = self.meetings(None, self.live)  # tick 0's: the pairs that start in range
        t0 = last_checkpoint = time.monotonic()
        ticks, status = 0, 0
        for t in range(self.steps):
            with self.cond:
                if not self.live:   # hold the clock until a robot is back (or give up)
                    self.c["ticks_held"] += 1
                    give_up = time.monotonic() + a.hold_timeout
                    while not self.live and (a.hold_timeout <= 0 or time.monotonic() < give_up):
                        self.cond.wait(0.1)
                    if not self.live:
                        print(f"world: no robot for {a.hold_timeout:g} s at tick {t}; ending", flush=True)
                        status = 1
                        break
                self.tick, self.acts = t, {}
                waiting = set(self.live)
            # robots save their state before they act on a marked frame: at most one mark a second, as the
            # native world does, and none on the last tick
            ckpt = (a.checkpoint_every > 0 and 0 < t < self.steps - 1 and t % a.checkpoint_every == 0
                    and time.monotonic() - last_checkpoint >= 1.0)
            last_checkpoint = time.monotonic() if ckpt else last_checkpoint
            self.c["checkpoints"] += ckpt
            for i in sorted(waiting):
                s.put(f"{p}/robot/{self.ids[i]}/sense", pack(
                    "sense", robot=self.ids[i], tick=t, x=float(self.pos[i, 0]), y=float(self.pos[i, 1]),
                    heading=float(self.heading[i]), quadrants=self.quadrants(i, waiting),
                    dirt=float(self.seen_dirt[i]), collision=bool(self.collision[i]), zone=0,
                    reward=float(self.reward[i]), met=self.met[i], checkpoint=ckpt))
                self.c["frames_sent"] += 1
            end = time.monotonic() + a.deadline
            with self.cond:
                while not (self.live & waiting) <= set(self.acts) and time.monotonic() < end:
                    self.cond.wait(max(0.0, end - time.monotonic()))
                self.c["acts_missing"] += len((self.live & waiting) - set(self.acts))
                acts = dict(self.acts)
                self.advance(t, acts)
                self.tick = t + 1  # closed: an act for t from now on is late, not taken and lost
            ticks = t + 1
            if ticks % a.observe_every == 0 or ticks == self.steps:
                self.observe(s, p, ticks)
        elapsed = time.monotonic() - t0
        s.put(f"{p}/control", pack("control", cmd="end", tick=ticks))
        t_end = time.monotonic() + 10
        with self.cond:   # let the robots write their state and leave
            while self.live and time.monotonic() < t_end:
                self.cond.wait(0.1)
        token.undeclare()
        s.close()  # undeclares the entities too (undeclaring a queryable before the close can leave a stale route)
        print(json.dumps({"ticks": ticks, "seconds": round(elapsed, 2),
                          "steps_per_second": round(ticks / max(elapsed, 1e-9), 1),
                          "total_dirt_end": round(self.total_dirt(ticks), 1), **self.c}, indent=1))
        return status


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-config", required=True, help="the run's config.json (swarm sim --out writes one)")
    ap.add_argument("--swarm", default="default")
    ap.add_argument("-l", "--listen", action="append", default=[], help="endpoint to listen on")
    ap.add_argument("-e", "--connect", action="append", default=[])
    ap.add_argument("--seed", type=int, default=None, help="world layout seed (default: the config's)")
    ap.add_argument("--deadline", type=float, default=2.0)
    ap.add_argument("--start-timeout", type=float, default=120.0)
    ap.add_argument("--observe-every", type=int, default=10)
    ap.add_argument("--checkpoint-every", type=int, default=100, help="frames marked checkpoint (0: none)")
    ap.add_argument("--hold-timeout", type=float, default=60.0, help="end after this long with no robot (0: no)")
    args = ap.parse_args()
    args.listen = args.listen or ["tcp/127.0.0.1:7447"]
    return World(args).run()


if __name__ == "__main__":
    raise SystemExit(main())
