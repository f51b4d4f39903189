"""The wire format: every key expression and every payload of the distributed runtime.

Nobody else builds a key string or packs a payload. Payloads are msgpack maps carrying the
protocol version `v`; arrays travel as {"dtype", "shape", "data"} with raw little-endian bytes.
Every decoder caps the size, unpacks with bounded lengths, checks the schema (types, finite
floats, bounded arrays) and raises WireError on anything else; callers count and drop those.
See docs/protocol.md.
"""

from __future__ import annotations

import math
import re
import secrets
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
PREFIX = "asico"
ANY_WORLD_ALIVE = f"{PREFIX}/*/alive/world"  # the world's liveliness token of any swarm (Keys.alive_world)
MAX_SMALL = 64 * 1024  # sense, act, public state, status, control
MAX_LARGE = 4 * 1024 * 1024  # world observation frames (every body's pose)
MAX_ARRAY_ITEMS = 1_000_000
ROBOT_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}\Z")  # \Z: "$" would also take a trailing newline
ROBOT_LEAVES = ("sense", "act", "genome")  # the keys under robot/<id>/ (Keys.sense, act, genome)
QUERY_TICK = re.compile(r"^-?[0-9]{1,18}\Z")  # ASCII digits only: str.isdigit() also takes '²' and '١'
SWARM_NAME = ROBOT_ID
ALLOWED_DTYPES = {"<f8", "<i8", "|b1", "<f4", "<i4"}


class WireError(ValueError):
    """A payload that is not what its key promises; the reason is the message."""


# ----------------------------------------------------------------------------- keys

WORLD_INSTANCE = re.compile(r"[0-9a-f]{16}")  # a world process's own token: alive/worlds/<16 hex digits>


def new_world_instance() -> str:
    """A world process's instance, for its own token: random, so a second world of one swarm shows."""
    return secrets.token_hex(8)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one swarm: everything lives under asico/<swarm>/."""

    swarm: str

    def __post_init__(self) -> None:
        if not SWARM_NAME.match(self.swarm):
            raise ValueError(f"swarm name {self.swarm!r} must be 1-64 letters, digits, '-' or '_'")

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.swarm}"

    def sense(self, robot: str) -> str:
        return f"{self.root}/robot/{robot}/sense"

    def act(self, robot: str) -> str:
        return f"{self.root}/robot/{robot}/act"

    @property
    def all_acts(self) -> str:
        return f"{self.root}/robot/*/act"

    def genome(self, robot: str) -> str:
        return f"{self.root}/robot/{robot}/genome"

    def alive_robot(self, robot: str) -> str:
        return f"{self.root}/alive/robot/{robot}"

    @property
    def alive_robots(self) -> str:
        return f"{self.root}/alive/robot/*"

    @property
    def alive_world(self) -> str:
        return f"{self.root}/alive/world"

    def alive_world_instance(self, instance: str) -> str:
        """One world process's own token beside `alive_world` (whose key all worlds share, and Zenoh reports
        once): how a world learns of a second world of its swarm."""
        return f"{self.root}/alive/worlds/{instance}"

    @property
    def alive_world_instances(self) -> str:
        return f"{self.root}/alive/worlds/*"

    def world_instance_of(self, key: str) -> str | None:
        """The instance a world's own token names (16 hex digits, new_world_instance), or None for a key of
        another form."""
        prefix, _, instance = key.rpartition("/")
        return instance if prefix == f"{self.root}/alive/worlds" and WORLD_INSTANCE.fullmatch(instance) else None

    @property
    def observe_world(self) -> str:
        return f"{self.root}/observe/world"

    def observe_robot(self, robot: str) -> str:
        return f"{self.root}/observe/robot/{robot}"

    @property
    def observe_robots(self) -> str:
        return f"{self.root}/observe/robot/*"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    @property
    def run(self) -> str:
        return f"{self.root}/run"

    def run_asking_for(self, robot: str) -> str:
        """The `run` selector of a robot about to declare itself: the world's answer also says whether it has a
        robot of that id already (RunInfo.present)."""
        return f"{self.run}?robot={robot}"

    def robot_of(self, key: str) -> str:
        """The robot id in a key such as asico/<swarm>/robot/<id>/act or .../alive/robot/<id>.

        Read after this swarm's root, so a swarm named `robot` or a key of another swarm is not misread. Only
        those keys themselves: a token on a key that merely intersects one (`alive/robot/r01/**`, `*/robot/r01`),
        which Zenoh hands a subscriber of `alive/robot/*` with that key, is no robot's."""
        prefix = self.root + "/"
        parts = key[len(prefix):].split("/") if key.startswith(prefix) else []
        if len(parts) == 3 and parts[0] == "robot" and parts[2] in ROBOT_LEAVES and ROBOT_ID.match(parts[1]):
            return parts[1]
        if len(parts) == 3 and parts[0] in ("alive", "observe") and parts[1] == "robot" and ROBOT_ID.match(parts[2]):
            return parts[2]
        raise WireError(f"no robot id in key {key[:100]!r}")


def robot_id(index: int, robots: int) -> str:
    """r00..r19 for 20 robots, r000..r999 for 1000: ids sort like indices."""
    return f"r{index:0{max(2, len(str(robots - 1)))}d}"


def parse_robot_ids(text: str, robots: int) -> list[str]:
    """`r00-r09`, `r00,r05,r07`, `0-9` or a mix, as robot ids of a swarm of `robots`, in order."""
    ids: list[int] = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        lo, sep, hi = item.partition("-")
        try:
            if not all(x.removeprefix("r").isascii() for x in (lo, hi)):
                raise ValueError  # int() would read '١' as 1
            a = int(lo.removeprefix("r"))
            b = int(hi.removeprefix("r")) if sep else a
        except ValueError:
            raise ValueError(f"{item!r} is not a robot id or a range such as r00-r09") from None
        if a > b:
            raise ValueError(f"{item!r}: a range goes from low to high ({robot_id(b, robots)}-{robot_id(a, robots)})")
        if not 0 <= a <= b < robots:
            last = robot_id(robots - 1, robots)
            raise ValueError(f"{item!r} is outside a swarm of {robots} robots ({robot_id(0, robots)}..{last})")
        if twice := sorted(set(ids) & set(range(a, b + 1))):
            raise ValueError(f"{robot_id(twice[0], robots)} is given twice")
        ids.extend(range(a, b + 1))
    if not ids:
        raise ValueError("no robot ids given")
    return [robot_id(i, robots) for i in sorted(set(ids))]


def robot_index(rid: str) -> int:
    if not (rid.startswith("r") and rid[1:].isascii() and rid[1:].isdigit()):
        raise ValueError(f"robot id {rid!r} is not r<number>")
    return int(rid[1:])


# ----------------------------------------------------------------------------- arrays
def pack_array(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder not in ("|", "<", "=") else a.dtype
    a = a.astype(dt, copy=False)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(obj: Any, what: str) -> np.ndarray:
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise WireError(f"{what}: an array is a map of dtype, shape and data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if type(dtype) is not str or dtype not in ALLOWED_DTYPES:
        raise WireError(f"{what}: dtype {dtype!r} not allowed")
    # each dimension bounded too: an empty array with one of 2**62 passed the count, and numpy's reshape raised a
    # ValueError, not a WireError, on a receive thread (a traceback in swarm watch for each, none counted)
    if not isinstance(shape, list) or len(shape) > 4 or \
            not all(type(d) is int and 0 <= d <= MAX_ARRAY_ITEMS for d in shape):
        raise WireError(f"{what}: bad shape {shape!r}")
    count = math.prod(shape)
    if count > MAX_ARRAY_ITEMS or not isinstance(data, bytes) or len(data) != count * np.dtype(dtype).itemsize:
        raise WireError(f"{what}: {len(data) if isinstance(data, bytes) else '?'} bytes do not make shape {shape}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


# ----------------------------------------------------------------------------- decoding helpers
def _unpack(raw: bytes | bytearray | memoryview, cap: int, kind: str) -> dict[str, Any]:
    if not isinstance(raw, bytes | bytearray | memoryview):
        raise WireError("payload is not bytes")
    if len(raw) > cap:
        raise WireError(f"payload of {len(raw)} bytes over the {cap}-byte cap")
    try:
        obj = msgpack.unpackb(bytes(raw), raw=False, strict_map_key=True,
                              max_str_len=cap, max_bin_len=cap, max_array_len=MAX_ARRAY_ITEMS,
                              max_map_len=256)
    except Exception as exc:  # msgpack raises several unrelated types on bad input
        raise WireError(f"not msgpack: {type(exc).__name__}") from None
    if not isinstance(obj, dict):
        raise WireError("payload is not a map")
    version = obj.get("v")
    if type(version) is not int or version != PROTOCOL_VERSION:  # True and 1.0 are not version 1
        raise WireError(f"protocol version {version!r}, expected {PROTOCOL_VERSION}")
    if obj.get("t") != kind:  # another message's fields may fit: the type says what it is
        raise WireError(f"payload type {obj.get('t')!r}, expected {kind!r}")
    return obj


def _get(obj: dict[str, Any], name: str, kind: type | tuple[type, ...], what: str) -> Any:
    """obj[name] if its exact type is `kind` (msgpack gives exact types; a bool is never a number)."""
    try:
        value = obj[name]
    except KeyError:
        raise WireError(f"{what}: missing {name!r}") from None
    t = type(value)
    if t is kind or (type(kind) is tuple and t in kind):
        return value
    raise WireError(f"{what}: {name!r} is {t.__name__}")


def _num(obj: dict[str, Any], name: str, what: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    try:
        value = obj[name]
    except KeyError:
        raise WireError(f"{what}: missing {name!r}") from None
    t = type(value)
    if t is int:
        value = float(value)
    elif t is not float:
        raise WireError(f"{what}: {name!r} is {t.__name__}")
    # value - value is 0.0 exactly for every finite float, NaN for inf and NaN
    if not (lo <= value <= hi and value - value == 0.0):
        raise WireError(f"{what}: {name!r}={value!r} out of range")
    return value


def _int(obj: dict[str, Any], name: str, what: str, lo: int = 0, hi: int = 2**62) -> int:
    value = _get(obj, name, int, what)
    if not lo <= value <= hi:
        raise WireError(f"{what}: {name!r}={value!r} out of range")
    return value


def _is_rid(value: Any) -> bool:
    return type(value) is str and ROBOT_ID.match(value) is not None


def _rid(obj: dict[str, Any], name: str, what: str) -> str:
    value = _get(obj, name, str, what)
    if ROBOT_ID.match(value) is None:
        raise WireError(f"{what}: bad robot id {value!r}")
    return value


def _opt_num(obj: dict[str, Any], name: str, what: str) -> float | None:
    if obj.get(name) is None:
        return None
    return _num(obj, name, what)


def _pack(d: dict[str, Any]) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, **d}, use_bin_type=True)


# ----------------------------------------------------------------------------- messages
@dataclass
class Sense:
    """World -> robot, one per tick: the robot's sensor frame (see worldsim.world and docs/protocol.md)."""

    robot: str
    tick: int
    x: float
    y: float
    heading: float
    quadrants: tuple[int, int, int, int]
    dirt_here: float
    collision: bool
    zone: int
    reward: float
    met: list[str]
    # the world checkpoints once this tick's acts are in: the robot keeps its state after this tick, to
    # return to when a world restarted from that checkpoint replays the ticks after it
    checkpoint: bool = False


def encode_sense(m: Sense) -> bytes:
    fields = {"t": "sense", "robot": m.robot, "tick": m.tick, "x": m.x, "y": m.y, "heading": m.heading,
              "quadrants": list(m.quadrants), "dirt": m.dirt_here, "collision": m.collision, "zone": m.zone,
              "reward": m.reward, "met": list(m.met)}
    if m.checkpoint:  # only then: the field is optional, and a tick's frames are the runtime's hot path
        fields["checkpoint"] = True
    return _pack(fields)


def decode_sense(raw: bytes) -> Sense:
    o = _unpack(raw, MAX_SMALL, "sense")
    fast = _sense_fast(o)  # a robot decodes one a tick: the common, well-formed frame in one pass
    return fast if fast is not None else _sense_checked(o)


def _sense_fast(o: dict[str, Any]) -> Sense | None:
    """The frame if every field is of its usual exact type and in range, else None (then
    `_sense_checked` finds and names what is wrong)."""
    try:
        robot, tick, x, y, heading = o["robot"], o["tick"], o["x"], o["y"], o["heading"]
        quadrants, dirt, collision, zone, reward, met = (o["quadrants"], o["dirt"], o["collision"], o["zone"],
                                                         o["reward"], o["met"])
    except KeyError:
        return None
    checkpoint = o.get("checkpoint", False)
    if type(checkpoint) is not bool:
        return None
    if not (type(x) is float and type(y) is float and type(heading) is float and type(dirt) is float
            and type(reward) is float and type(tick) is int and type(zone) is int and type(collision) is bool
            and type(robot) is str and type(quadrants) is list and type(met) is list and len(quadrants) == 4):
        return None
    q0, q1, q2, q3 = quadrants
    # v - v == 0.0 holds for every finite float, and is NaN for inf and NaN
    if not (x - x == 0.0 and y - y == 0.0 and -4.0 <= heading <= 4.0 and 0.0 <= dirt and dirt - dirt == 0.0
            and 0.0 <= reward and reward - reward == 0.0 and 0 <= tick <= 2**62 and 0 <= zone <= 2
            and type(q0) is int and type(q1) is int and type(q2) is int and type(q3) is int
            and 0 <= q0 < 2**31 and 0 <= q1 < 2**31 and 0 <= q2 < 2**31 and 0 <= q3 < 2**31
            and ROBOT_ID.match(robot) is not None and (not met or (len(met) <= 10_000 and all(map(_is_rid, met))))):
        return None
    return Sense(robot, tick, x, y, heading, (q0, q1, q2, q3), dirt, collision, zone, reward, met, checkpoint)


def _sense_checked(o: dict[str, Any]) -> Sense:
    w = "sense"
    quadrants = _get(o, "quadrants", list, w)
    if len(quadrants) != 4 or not all(type(q) is int and 0 <= q < 2**31 for q in quadrants):
        raise WireError("sense: quadrants must be 4 non-negative integers")
    met = _get(o, "met", list, w)
    if met and (len(met) > 10_000 or not all(map(_is_rid, met))):
        raise WireError("sense: met must be a list of robot ids")
    return Sense(robot=_rid(o, "robot", w), tick=_int(o, "tick", w), x=_num(o, "x", w), y=_num(o, "y", w),
                 heading=_num(o, "heading", w, -4.0, 4.0), quadrants=tuple(quadrants),
                 dirt_here=_num(o, "dirt", w, 0.0), collision=_get(o, "collision", bool, w),
                 zone=_int(o, "zone", w, 0, 2), reward=_num(o, "reward", w, 0.0), met=met,
                 checkpoint=_get(o, "checkpoint", bool, w) if "checkpoint" in o else False)


@dataclass
class Act:
    """Robot -> world, one per tick: the turn rate (rad/step) and the tool (1 sweep, 2 vacuum)."""

    robot: str
    tick: int
    turn: float
    tool: int


def encode_act(m: Act) -> bytes:
    return _pack({"t": "act", "robot": m.robot, "tick": m.tick, "turn": m.turn, "tool": m.tool})


def decode_act(raw: bytes) -> Act:
    o, w = _unpack(raw, MAX_SMALL, "act"), "act"
    return Act(robot=_rid(o, "robot", w), tick=_int(o, "tick", w), turn=_num(o, "turn", w, -10.0, 10.0),
               tool=_int(o, "tool", w, 1, 2))


@dataclass
class PublicState:
    """Robot -> robot, the reply to a genome query: the robot's public state at the end of a tick."""

    robot: str
    tick: int
    genome: np.ndarray
    utility: float | None
    individual: str


def encode_public(m: PublicState) -> bytes:
    return _pack({"t": "public", "robot": m.robot, "tick": m.tick, "genome": pack_array(m.genome.astype("<f8")),
                  "utility": m.utility, "individual": m.individual})


def decode_public(raw: bytes, genes: int | None = None) -> PublicState:
    o, w = _unpack(raw, MAX_SMALL, "public"), "public"
    genome = unpack_array(_get(o, "genome", dict, w), "public.genome")
    if genome.dtype.str != "<f8" or genome.ndim != 1 or (genes is not None and genome.size != genes):
        raise WireError(f"public: genome must be {genes or 'n'} float64 values")
    if not np.all(np.isfinite(genome)):
        raise WireError("public: genome has non-finite genes")
    individual = _get(o, "individual", str, w)
    if len(individual) > 128:
        raise WireError("public: individual name too long")
    return PublicState(robot=_rid(o, "robot", w), tick=_int(o, "tick", w, -1), genome=genome,
                       utility=_opt_num(o, "utility", w), individual=individual)


@dataclass
class Status:
    """Robot -> observers, every log interval and at the end: how the robot is doing."""

    robot: str
    tick: int
    utility: float | None
    energy: float
    generation: int
    tool: int
    deaths: int
    embryo_updates: int
    genome: np.ndarray
    counters: dict[str, int] = field(default_factory=dict)
    final: bool = False


def encode_status(m: Status) -> bytes:
    return _pack({"t": "status", "robot": m.robot, "tick": m.tick, "utility": m.utility, "energy": m.energy,
                  "generation": m.generation, "tool": m.tool, "deaths": m.deaths, "embryo_updates": m.embryo_updates,
                  "genome": pack_array(m.genome.astype("<f8")), "counters": dict(m.counters), "final": m.final})


def decode_status(raw: bytes) -> Status:
    o, w = _unpack(raw, MAX_SMALL, "status"), "status"
    counters = _get(o, "counters", dict, w)
    if len(counters) > 64 or not all(type(k) is str and type(v) is int for k, v in counters.items()):
        raise WireError("status: counters must map names to integers")
    genome = unpack_array(_get(o, "genome", dict, w), "status.genome")
    if genome.ndim != 1 or genome.dtype.str != "<f8" or not np.all(np.isfinite(genome)):
        raise WireError("status: genome must be a vector of finite float64 values")
    return Status(robot=_rid(o, "robot", w), tick=_int(o, "tick", w), utility=_opt_num(o, "utility", w),
                  energy=_num(o, "energy", w), generation=_int(o, "generation", w), tool=_int(o, "tool", w, 0, 2),
                  deaths=_int(o, "deaths", w), embryo_updates=_int(o, "embryo_updates", w), genome=genome,
                  counters=counters, final=_get(o, "final", bool, w))


@dataclass
class WorldFrame:
    """World -> observers, every few ticks: the state of the world as a viewer needs it."""

    tick: int
    steps: int
    total_dirt: float
    cells: int
    width: int
    height: int
    robots: list[str]
    pos: np.ndarray
    active: np.ndarray
    dirt_sweep: float | None = None
    dirt_vacuum: float | None = None
    mode: str = "lockstep"


def encode_world(m: WorldFrame) -> bytes:
    return _pack({"t": "world", "tick": m.tick, "steps": m.steps, "total_dirt": m.total_dirt, "cells": m.cells,
                  "width": m.width, "height": m.height, "robots": m.robots, "pos": pack_array(m.pos),
                  "active": pack_array(m.active), "dirt_sweep": m.dirt_sweep, "dirt_vacuum": m.dirt_vacuum,
                  "mode": m.mode})


def decode_world(raw: bytes) -> WorldFrame:
    o, w = _unpack(raw, MAX_LARGE, "world"), "world"
    robots = _get(o, "robots", list, w)
    if not all(map(_is_rid, robots)):
        raise WireError("world: robots must be robot ids")
    pos = unpack_array(_get(o, "pos", dict, w), "world.pos")
    active = unpack_array(_get(o, "active", dict, w), "world.active")
    if pos.shape != (len(robots), 2) or active.shape != (len(robots),):
        raise WireError("world: pos and active must have one row per robot")
    if pos.dtype.str != "<f8" or active.dtype.str != "|b1" or not np.all(np.isfinite(pos)):
        raise WireError("world: pos must be finite float64 values and active booleans")
    mode = _get(o, "mode", str, w)
    if mode not in ("lockstep", "realtime"):
        raise WireError(f"world: unknown mode {mode[:20]!r}")
    steps = _int(o, "steps", w)
    # ticks run so far, of the run's steps: a frame past them told swarm watch a run had finished that had not
    return WorldFrame(tick=_int(o, "tick", w, 0, steps), steps=steps, total_dirt=_num(o, "total_dirt", w, 0.0),
                      cells=_int(o, "cells", w), width=_int(o, "width", w), height=_int(o, "height", w),
                      robots=robots, pos=pos, active=active, dirt_sweep=_opt_num(o, "dirt_sweep", w),
                      dirt_vacuum=_opt_num(o, "dirt_vacuum", w), mode=mode)


@dataclass
class Control:
    """World -> everyone: `start` (all robots are here, tick 0 follows) and `end` (the run is over)."""

    cmd: str
    tick: int


def encode_control(m: Control) -> bytes:
    return _pack({"t": "control", "cmd": m.cmd, "tick": m.tick})


def decode_control(raw: bytes) -> Control:
    o, w = _unpack(raw, MAX_SMALL, "control"), "control"
    cmd = _get(o, "cmd", str, w)
    if cmd not in ("start", "end"):
        raise WireError(f"control: unknown command {cmd!r}")
    return Control(cmd=cmd, tick=_int(o, "tick", w))


@dataclass
class RunInfo:
    """The world's answer on `run`: its run id and its config.json, so a robot started for another run
    (another seed, steps, scenario or brain) finds out, and an outside robot learns the genome layout."""

    run_id: str
    config: str  # the run's config.json, as JSON text
    present: bool | None = None  # asked with `robot=<id>`: whether the world has a robot of that id (its token)


def encode_run(m: RunInfo) -> bytes:
    extra = {} if m.present is None else {"present": m.present}
    return _pack({"t": "run", "run_id": m.run_id, "config": m.config, **extra})


def decode_run(raw: bytes) -> RunInfo:
    o, w = _unpack(raw, MAX_SMALL, "run"), "run"
    return RunInfo(run_id=_get(o, "run_id", str, w), config=_get(o, "config", str, w),
                   present=_get(o, "present", bool, w) if o.get("present") is not None else None)


def parse_query_robot(parameters: str) -> str | None:
    """The `robot=<id>` parameter of a `run` query's selector (Keys.run_asking_for), if it names a robot id."""
    if len(parameters) > 256:
        return None
    for part in parameters.split(";") if parameters else []:
        name, _, value = part.partition("=")
        if name == "robot":
            return value if ROBOT_ID.match(value) else None
    return None


def parse_query_tick(parameters: str) -> int | None:
    """The `tick=<n>` parameter of a genome query's selector; None (the latest state) without one."""
    if len(parameters) > 256:
        raise WireError("genome query parameters too long")
    for part in parameters.split(";") if parameters else []:
        name, _, value = part.partition("=")
        if name == "tick":
            if QUERY_TICK.match(value):
                return int(value)
            raise WireError(f"genome query with a bad tick: {value[:40]!r}")
    return None


class Rejects(Counter):
    """Counts of dropped payloads, by key kind."""

    def reject(self, kind: str) -> None:
        self[kind] += 1
