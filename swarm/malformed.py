"""Malformed payloads, from a seeded stream, for the injector (`python -m swarm.injector`).

Every kind of bad input a process must count and drop: random bytes, valid msgpack with the wrong
schema, truncated, oversized, NaN and inf, another protocol version, a field of the wrong type, a
bool for a number, and payloads that decode but are wrong for the key they arrive on (another
robot's frame, an act for another robot or a tick never sent, a public state nobody asked for).
Each payload is checked against the decoder of the key it is meant for, so a process reading that
key must reject every one: the injector's counts and the processes' rejection counts must agree.
Pure: numpy, msgpack and swarm.wire, no transport.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from swarm import wire

CORRUPTIONS = ("random_bytes", "wrong_schema", "truncated", "oversized", "non_finite", "wrong_version",
               "wrong_type", "bool_for_number", "semantic")
FUTURE_TICK = 2**40  # an act for this tick answers a frame no world ever sent
BAD_VERSIONS: tuple[Any, ...] = (0, 2, 3, -1, 255, 2**31, True, False, 1.0, "1", None, [1], {"v": 1})
BAD_TICKS = ("abc", "", "1.5", "--3", "+3", "0x10", "1e3", "²", "١٢", "-", " 7", "7 ", "9" * 25, "NaN", "inf",
             "tick", "%31", "1,2")
BAD_CHUNKS = ("bad.{n}", "r {n}", "ü{n}", "r{n}!", "r" + "0" * 70 + "{n}", "x%{n}", "a=b{n}", "~{n}")


def pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def as_map(raw: bytes) -> dict[str, Any]:
    """A valid payload as the map it packs, ready to be corrupted."""
    return msgpack.unpackb(raw, raw=False)


class Maker:
    """Bad payloads for one key: corruptions of `template` (a valid message's map), each one passed
    by `refused` (True when a process reading the key must reject it). `semantic` makes the
    payloads that decode but do not belong on the key."""

    def __init__(self, rng: np.random.Generator, template: dict[str, Any], cap: int,
                 refused: Callable[[bytes], bool], semantic: Callable[[np.random.Generator], dict[str, Any]]):
        self.rng, self.template, self.cap, self.refused, self.semantic = rng, template, cap, refused, semantic
        self.numbers = [k for k, v in template.items() if type(v) in (int, float) and k != "v"]
        self.floats = [k for k, v in template.items() if type(v) is float]
        self.arrays = [k for k, v in template.items() if isinstance(v, dict) and v.get("dtype") == "<f8"]
        self.fields = [k for k in template if k != "v"]

    def make(self) -> tuple[str, bytes]:
        """(the corruption's name, the payload)."""
        for _ in range(100):
            kind = CORRUPTIONS[int(self.rng.integers(len(CORRUPTIONS)))]
            raw = getattr(self, "_" + kind)()
            if self.refused(raw):
                return kind, raw
        raise RuntimeError("100 payloads in a row were valid: the refusal check or the template is wrong")

    # ----------------------------------------------------------------- corruptions
    def _random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(0, 512)))

    def _wrong_schema(self) -> bytes:
        if self.rng.random() < 0.3:
            return pack(self.value(2))  # not a map at all
        d: dict[str, Any] = {"v": wire.PROTOCOL_VERSION, "t": self.template["t"]}
        for name in self.fields:
            if self.rng.random() < 0.5:
                d[name] = self.value(2)
        for i in range(int(self.rng.integers(0, 4))):
            d[f"f{i}"] = self.value(2)
        return pack(d)

    def _truncated(self) -> bytes:
        raw = pack(self.template)
        return raw[: int(self.rng.integers(0, len(raw)))]

    def _oversized(self) -> bytes:
        target = self.cap + int(self.rng.integers(1, 1024))
        d = dict(self.template, pad=b"")
        d["pad"] = b"\x00" * max(0, target - len(pack(d)))  # the bin header only grows: the result is over
        return pack(d)

    def _non_finite(self) -> bytes:
        d, bad = dict(self.template), [np.nan, np.inf, -np.inf][int(self.rng.integers(3))]
        if self.arrays and (not self.floats or self.rng.random() < 0.5):
            name = self.arrays[int(self.rng.integers(len(self.arrays)))]
            a = np.frombuffer(d[name]["data"], dtype="<f8").copy()
            if a.size:
                a[int(self.rng.integers(a.size))] = bad
                d[name] = dict(d[name], data=a.tobytes())
                return pack(d)
        names = self.floats or self.numbers
        d[names[int(self.rng.integers(len(names)))]] = float(bad)
        return pack(d)

    def _wrong_version(self) -> bytes:
        d = dict(self.template)
        if self.rng.random() < 0.1:
            del d["v"]
        else:
            d["v"] = BAD_VERSIONS[int(self.rng.integers(len(BAD_VERSIONS)))]
        return pack(d)

    def _wrong_type(self) -> bytes:
        d = dict(self.template)
        name = self.fields[int(self.rng.integers(len(self.fields)))]
        was = type(d[name])
        for _ in range(20):
            v = self.value(1)
            if type(v) is not was and not (was in (int, float) and type(v) in (int, float)):
                break
        d[name] = v
        return pack(d)

    def _bool_for_number(self) -> bytes:
        d = dict(self.template)
        d[self.numbers[int(self.rng.integers(len(self.numbers)))]] = bool(self.rng.random() < 0.5)
        return pack(d)

    def _semantic(self) -> bytes:
        return pack(self.semantic(self.rng))

    # ----------------------------------------------------------------- random values
    def value(self, depth: int) -> Any:
        r = self.rng
        kind = int(r.integers(9 if depth > 0 else 7))
        if kind == 0:
            return None
        if kind == 1:
            return bool(r.random() < 0.5)
        if kind == 2:
            return int(r.integers(-2**63, 2**63 - 1, dtype=np.int64)) >> int(r.integers(0, 63))
        if kind == 3:
            return float([np.nan, np.inf, -np.inf, r.normal() * 1e6, -0.0][int(r.integers(5))])
        if kind == 4:
            return "".join(chr(int(c)) for c in r.integers(32, 0x2FF, int(r.integers(0, 24))))
        if kind == 5:
            return r.bytes(int(r.integers(0, 64)))
        if kind == 6:
            return 2**64 - 1 - int(r.integers(0, 1000))  # msgpack's uint64 range, past int64
        if kind == 7:
            return [self.value(depth - 1) for _ in range(int(r.integers(0, 5)))]
        return {f"k{i}": self.value(depth - 1) for i in range(int(r.integers(0, 5)))}


# ----------------------------------------------------------------------------- makers, one per key
def _refuses(decode: Callable[[bytes], Any], wrong: Callable[[Any], bool]) -> Callable[[bytes], bool]:
    def refused(raw: bytes) -> bool:
        try:
            m = decode(raw)
        except wire.WireError:
            return True
        return wrong(m)

    return refused


def sense_maker(rng: np.random.Generator, rid: str) -> Maker:
    """For robot `rid`'s sense key; the semantic kind is a good frame addressed to another robot."""
    good = wire.Sense(rid, 0, 1.5, 2.5, 0.25, (0, 1, 0, 2), 10.0, False, 0, 0.5, [])
    template = as_map(wire.encode_sense(good))

    def semantic(r: np.random.Generator) -> dict[str, Any]:
        return dict(template, robot=f"{rid}x{int(r.integers(100))}", tick=int(r.integers(0, 10**6)))

    return Maker(rng, template, wire.MAX_SMALL, _refuses(wire.decode_sense, lambda m: m.robot != rid), semantic)


def act_maker(rng: np.random.Generator, rid: str, known: bool) -> Maker:
    """For the act key of `rid`: the world knows it (semantic: another robot's id, or a tick never sent)
    or does not (semantic: a good act, which is still from nobody the world knows)."""
    template = as_map(wire.encode_act(wire.Act(rid, 0, 0.1, 1)))

    def semantic(r: np.random.Generator) -> dict[str, Any]:
        if not known:
            return dict(template, tick=int(r.integers(0, 10**6)), turn=float(r.uniform(-1, 1)))
        if r.random() < 0.5:
            return dict(template, robot=f"{rid}x{int(r.integers(100))}")
        return dict(template, tick=FUTURE_TICK + int(r.integers(10**6)))

    if not known:
        return Maker(rng, template, wire.MAX_SMALL, lambda raw: True, semantic)
    wrong = _refuses(wire.decode_act, lambda m: m.robot != rid or m.tick >= FUTURE_TICK)
    return Maker(rng, template, wire.MAX_SMALL, wrong, semantic)


def control_maker(rng: np.random.Generator) -> Maker:
    """For the control key every robot reads; the semantic kind is an unknown command (`end` would stop them)."""
    template = as_map(wire.encode_control(wire.Control("start", 0)))

    def semantic(r: np.random.Generator) -> dict[str, Any]:
        return dict(template, cmd=["stop", "pause", "START", "end ", ""][int(r.integers(5))])

    return Maker(rng, template, wire.MAX_SMALL, _refuses(wire.decode_control, lambda m: False), semantic)


def public_maker(rng: np.random.Generator, peer: str, genes: int) -> Maker:
    """Replies for `peer`'s genome queryable; the semantic kind is a good state of another robot, of a tick
    nobody asks for (robots ask for t-1 >= -1) or with the wrong number of genes."""
    template = as_map(wire.encode_public(wire.PublicState(peer, 0, np.zeros(genes), 1.0, f"{peer}.0")))

    def semantic(r: np.random.Generator) -> dict[str, Any]:
        choice = int(r.integers(3))
        if choice == 0:
            return dict(template, robot=f"{peer}x{int(r.integers(100))}")
        if choice == 1:
            return dict(template, tick=-2 - int(r.integers(10**6)))
        return dict(template, genome=wire.pack_array(np.zeros(genes + 1 + int(r.integers(5)))))

    wrong = _refuses(lambda raw: wire.decode_public(raw, genes), lambda m: m.robot != peer or m.tick < -1)
    return Maker(rng, template, wire.MAX_SMALL, wrong, semantic)


def bad_parameters(rng: np.random.Generator) -> str:
    """Selector parameters a genome queryable must refuse: a bad tick value, or far too long."""
    for _ in range(100):
        r = float(rng.random())
        if r < 0.6:
            params = "tick=" + BAD_TICKS[int(rng.integers(len(BAD_TICKS)))]
        elif r < 0.8:
            pad = ";".join(f"p{i}=x" for i in range(int(rng.integers(60, 120))))  # distinct names: none merged
            params = f"tick={int(rng.integers(10**6))};{pad}"
        else:
            params = "tick=" + "".join(chr(int(c)) for c in rng.integers(0x21, 0x7E, int(rng.integers(1, 300))))
            params = params.replace("#", "%").replace("?", "%").replace(";", ",")  # one parameter, no fragments
        try:
            wire.parse_query_tick(params)
        except wire.WireError:
            return params
    raise RuntimeError("could not make bad selector parameters")


def bad_robot_chunk(rng: np.random.Generator, serial: int) -> str:
    """A key chunk in place of a robot id: not an id at all, or an id no swarm of ours has; a different
    one for each serial."""
    if rng.random() < 0.3:
        return f"u{serial}" if rng.random() < 0.5 else f"r{10**7 + serial}"
    return BAD_CHUNKS[int(rng.integers(len(BAD_CHUNKS)))].format(n=serial)
