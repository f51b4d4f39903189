"""The wire format: exact round trips, and property tests of every decoder against every kind of bad input.

Each decoder must turn any input into either its message or a WireError: a process counts and drops
WireErrors, so any other exception would be a bad payload that kills a process.
"""

import math
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from swarm import wire

DECODERS = [wire.decode_sense, wire.decode_act, wire.decode_public, wire.decode_status, wire.decode_world,
            wire.decode_control, wire.decode_run]
FAST = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def sample_sense() -> wire.Sense:
    return wire.Sense("r03", 12, 1.5, 2.25, -0.5, (1, 0, 2, 0), 33.0, True, 2, 4.5, ["r01", "r07"])


def test_every_message_round_trips_exactly() -> None:
    s = sample_sense()
    assert wire.decode_sense(wire.encode_sense(s)) == s
    a = wire.Act("r03", 12, -0.1234567890123, 2)
    assert wire.decode_act(wire.encode_act(a)) == a
    g = np.random.default_rng(0).uniform(-3, 3, 90)
    p = wire.decode_public(wire.encode_public(wire.PublicState("r03", 11, g, 12.5, "r3.4")), genes=90)
    assert np.array_equal(p.genome, g) and p.utility == 12.5 and p.individual == "r3.4"
    st_ = wire.Status("r03", 100, None, 250.0, 3, 1, 3, 9, g, {"queries_made": 4}, True)
    back = wire.decode_status(wire.encode_status(st_))
    assert back.utility is None and back.counters == {"queries_made": 4} and np.array_equal(back.genome, g)
    wf = wire.WorldFrame(5, 100, 1234.5, 1584, 44, 36, ["r00", "r01"], np.zeros((2, 2)), np.array([True, False]))
    assert wire.decode_world(wire.encode_world(wf)).robots == ["r00", "r01"]
    assert wire.decode_control(wire.encode_control(wire.Control("end", 9))) == wire.Control("end", 9)


def test_floats_travel_bit_for_bit() -> None:
    x = math.nextafter(0.1, 1.0)
    assert wire.decode_act(wire.encode_act(wire.Act("r00", 0, x, 1))).turn == x


def _raw(d: Any) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


ACT = {"v": 1, "t": "act", "robot": "r00", "tick": 1, "turn": 0.1, "tool": 1}


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1\xff\x00", "not msgpack"),
    (_raw([1, 2, 3]), "not a map"),
    (_raw({"v": 2, "t": "act"}), "protocol version"),
    (_raw(dict(ACT, v=True)), "protocol version"),
    (_raw(dict(ACT, v=1.0)), "protocol version"),
    (_raw(dict(ACT, t="sense")), "payload type"),
    (_raw(dict(ACT, turn=float("nan"))), "out of range"),
    (_raw(dict(ACT, turn=float("inf"))), "out of range"),
    (_raw(dict(ACT, tool=7)), "out of range"),
    (_raw(dict(ACT, robot="../x")), "bad robot id"),
    (_raw(dict(ACT, tick=True)), "bool"),
    (_raw({k: v for k, v in ACT.items() if k != "tick"}), "missing"),
    (b"\x00" * (wire.MAX_SMALL + 1), "cap"),
])
def test_bad_act_payloads_are_refused_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(wire.WireError, match=reason):
        wire.decode_act(payload)


def test_arrays_must_match_their_shape_and_dtype() -> None:
    good = wire.pack_array(np.arange(4.0))
    assert wire.unpack_array(good, "x").tolist() == [0.0, 1.0, 2.0, 3.0]
    for bad in [dict(good, shape=[5]), dict(good, dtype="object"), dict(good, data=b"123"),
                dict(good, shape=[-1]), {"dtype": "<f8"}, dict(good, shape=[True, 4]), dict(good, dtype=["<f8"]),
                dict(good, shape=[2**40, 2**40])]:
        with pytest.raises(wire.WireError):
            wire.unpack_array(bad, "x")


def test_a_genome_of_the_wrong_length_or_with_nan_is_refused() -> None:
    g = np.zeros(90)
    raw = wire.encode_public(wire.PublicState("r01", 3, g, 1.0, "r1.0"))
    with pytest.raises(wire.WireError):
        wire.decode_public(raw, genes=91)
    g[5] = np.nan
    with pytest.raises(wire.WireError):
        wire.decode_public(wire.encode_public(wire.PublicState("r01", 3, g, 1.0, "r1.0")), genes=90)


# ----------------------------------------------------------------------------- valid messages
rids = st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z")
ticks = st.integers(0, 2**62)
finite = st.floats(allow_nan=False, allow_infinity=False)
positive = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
maybe = st.none() | finite
genomes = arrays("<f8", st.integers(0, 120), elements=finite)

senses = st.builds(wire.Sense, robot=rids, tick=ticks, x=finite, y=finite, heading=st.floats(-4.0, 4.0),
                   quadrants=st.tuples(*[st.integers(0, 2**31 - 1)] * 4), dirt_here=positive,
                   collision=st.booleans(), zone=st.integers(0, 2), reward=positive, met=st.lists(rids, max_size=20),
                   checkpoint=st.booleans())
acts = st.builds(wire.Act, robot=rids, tick=ticks, turn=st.floats(-10.0, 10.0), tool=st.integers(1, 2))
publics = st.builds(wire.PublicState, robot=rids, tick=st.integers(-1, 2**62), genome=genomes, utility=maybe,
                    individual=st.text(max_size=128))
statuses = st.builds(wire.Status, robot=rids, tick=ticks, utility=maybe, energy=finite, generation=ticks,
                     tool=st.integers(0, 2), deaths=ticks, embryo_updates=ticks, genome=genomes,
                     counters=st.dictionaries(st.text(max_size=20), st.integers(-2**63, 2**63 - 1), max_size=64),
                     final=st.booleans())
worlds = st.tuples(st.integers(0, 12), ticks).flatmap(lambda n_steps: st.builds(  # a frame's tick is of its steps
    wire.WorldFrame, tick=st.integers(0, n_steps[1]), steps=st.just(n_steps[1]), total_dirt=positive, cells=ticks,
    width=ticks, height=ticks, robots=st.lists(rids, min_size=n_steps[0], max_size=n_steps[0]),
    pos=arrays("<f8", (n_steps[0], 2), elements=finite), active=arrays("|b1", (n_steps[0],)), dirt_sweep=maybe,
    dirt_vacuum=maybe, mode=st.sampled_from(["lockstep", "realtime"])))
controls = st.builds(wire.Control, cmd=st.sampled_from(["start", "end"]), tick=ticks)

# kind: (encode, decode, valid messages, the type of each field)
MESSAGES = {
    "sense": (wire.encode_sense, wire.decode_sense, senses,
              {"robot": "str", "tick": "int", "x": "num", "y": "num", "heading": "num", "quadrants": "list",
               "dirt": "num", "collision": "bool", "zone": "int", "reward": "num", "met": "list",
               "checkpoint": "optbool"}),
    "act": (wire.encode_act, wire.decode_act, acts, {"robot": "str", "tick": "int", "turn": "num", "tool": "int"}),
    "public": (wire.encode_public, wire.decode_public, publics,
               {"robot": "str", "tick": "int", "genome": "array", "utility": "optnum", "individual": "str"}),
    "status": (wire.encode_status, wire.decode_status, statuses,
               {"robot": "str", "tick": "int", "utility": "optnum", "energy": "num", "generation": "int",
                "tool": "int", "deaths": "int", "embryo_updates": "int", "genome": "array", "counters": "map",
                "final": "bool"}),
    "world": (wire.encode_world, wire.decode_world, worlds,
              {"tick": "int", "steps": "int", "total_dirt": "num", "cells": "int", "width": "int", "height": "int",
               "robots": "list", "pos": "array", "active": "array", "dirt_sweep": "optnum", "dirt_vacuum": "optnum",
               "mode": "str"}),
    "control": (wire.encode_control, wire.decode_control, controls, {"cmd": "str", "tick": "int"}),
}
KINDS = sorted(MESSAGES)
ALLOWED = {"int": {int}, "num": {int, float}, "optnum": {int, float, type(None)}, "str": {str}, "bool": {bool},
           "optbool": {bool}, "list": {list}, "map": {dict}, "array": {dict}}
NUMBERS = {"int", "num", "optnum"}

leaves = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
          | st.binary(max_size=64))
values = st.recursive(leaves, lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=10), c, max_size=6),
                      max_leaves=20)


def _same(a: object, b: object) -> bool:
    """Dataclass equality, with arrays compared bit for bit."""
    for name, x in vars(a).items():
        y = getattr(b, name)
        if isinstance(x, np.ndarray):
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif x != y and not (isinstance(x, float) and x.hex() == y.hex()):
            return False
    return True


def _map(kind: str, draw: Callable) -> dict[str, Any]:
    """A valid message of `kind` as the unpacked msgpack map, ready to be corrupted."""
    encode, _, messages, _ = MESSAGES[kind]
    return msgpack.unpackb(encode(draw(messages)), raw=False)


def _refused(kind: str, d: Any) -> None:
    with pytest.raises(wire.WireError):
        MESSAGES[kind][1](_raw(d))


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_every_valid_message_round_trips(kind: str, data: st.DataObject) -> None:
    encode, decode, messages, _ = MESSAGES[kind]
    m = data.draw(messages)
    raw = encode(m)
    assert len(raw) <= wire.MAX_SMALL or kind == "world"
    assert _same(decode(raw), m)


@FAST
@given(st.binary(max_size=2048))
def test_random_bytes_only_ever_raise_wire_errors(data: bytes) -> None:
    for decode in DECODERS:
        try:
            decode(data)
        except wire.WireError:
            pass


@FAST
@given(st.dictionaries(st.sampled_from(sorted({f for *_, fields in MESSAGES.values() for f in fields} | {"t"})),
                       values, max_size=12), st.sampled_from(KINDS))
def test_valid_msgpack_with_a_wrong_schema_only_raises_wire_errors(d: dict[str, Any], kind: str) -> None:
    d.setdefault("v", 1)
    d.setdefault("t", kind)
    for decode in DECODERS:
        try:
            decode(_raw(d))
        except wire.WireError:
            pass


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_a_truncated_payload_is_refused(kind: str, data: st.DataObject) -> None:
    raw = MESSAGES[kind][0](data.draw(MESSAGES[kind][2]))
    cut = data.draw(st.integers(0, len(raw) - 1))
    with pytest.raises(wire.WireError):
        MESSAGES[kind][1](raw[:cut])


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_another_version_or_type_is_refused(kind: str, data: st.DataObject) -> None:
    d = _map(kind, data.draw)
    d["v"] = data.draw(values.filter(lambda v: not (type(v) is int and v == wire.PROTOCOL_VERSION)))
    _refused(kind, d)
    d = _map(kind, data.draw)
    d["t"] = data.draw(values.filter(lambda v: v != kind) | st.sampled_from([k for k in KINDS if k != kind]))
    _refused(kind, d)
    d = _map(kind, data.draw)
    del d[data.draw(st.sampled_from(["v", "t"]))]
    _refused(kind, d)


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_a_field_of_the_wrong_type_or_a_missing_field_is_refused(kind: str, data: st.DataObject) -> None:
    fields = MESSAGES[kind][3]
    d = _map(kind, data.draw)
    name = data.draw(st.sampled_from(sorted(fields)))
    d[name] = data.draw(values.filter(lambda v: type(v) not in ALLOWED[fields[name]]))
    _refused(kind, d)
    required = sorted(f for f, t in fields.items() if not t.startswith("opt"))  # optional: nil, or false if absent
    d = _map(kind, data.draw)
    del d[data.draw(st.sampled_from(required))]
    _refused(kind, d)


@pytest.mark.parametrize("kind", KINDS)
@FAST
@given(data=st.data())
def test_nan_inf_or_a_bool_for_a_number_is_refused(kind: str, data: st.DataObject) -> None:
    fields = MESSAGES[kind][3]
    d = _map(kind, data.draw)
    floats = sorted(f for f, t in fields.items() if t in ("num", "optnum"))
    if floats:
        d[data.draw(st.sampled_from(floats))] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        _refused(kind, d)
    d = _map(kind, data.draw)
    d[data.draw(st.sampled_from(sorted(f for f, t in fields.items() if t in NUMBERS)))] = data.draw(st.booleans())
    _refused(kind, d)


@pytest.mark.parametrize("kind,field", [("public", "genome"), ("status", "genome"), ("world", "pos")])
@FAST
@given(data=st.data(), bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_a_non_finite_value_inside_an_array_is_refused(kind: str, field: str, data: st.DataObject, bad: float) -> None:
    d = _map(kind, data.draw)
    a = np.frombuffer(d[field]["data"], dtype="<f8").copy()
    if a.size == 0:
        return  # nothing to corrupt in an empty array; the other examples cover it
    a[data.draw(st.integers(0, a.size - 1))] = bad
    d[field]["data"] = a.tobytes()
    _refused(kind, d)


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=15, deadline=None)  # each example packs two payloads of up to 4 MiB
@given(data=st.data(), over=st.integers(1, 4096))
def test_a_payload_over_its_cap_is_refused_and_one_at_the_cap_is_not(kind: str, data: st.DataObject, over: int) -> None:
    cap = wire.MAX_LARGE if kind == "world" else wire.MAX_SMALL
    d = _map(kind, data.draw)
    for size in (cap, cap + over):
        # unknown fields are ignored: only the size can make this payload bad. A bin field comes
        # within 32 bytes of the size (its header grows from 2 to 3 to 5 bytes with its length), a
        # fixstr of at most 31 characters (one header byte) makes up the rest exactly.
        d.update(pad=b"", fill="")
        d["pad"] = b"x" * (size - len(_raw(d)) - 30)
        d["fill"] = "y" * (size - len(_raw(d)))
        raw = _raw(d)
        assert len(raw) == size
        if size <= cap:
            MESSAGES[kind][1](raw)
        else:
            with pytest.raises(wire.WireError, match="cap"):
                MESSAGES[kind][1](raw)


# ----------------------------------------------------------------------------- selectors and keys
@FAST
@given(st.text(max_size=300))
def test_query_parameters_give_a_tick_none_or_a_wire_error(text: str) -> None:
    try:
        tick = wire.parse_query_tick(text)
    except wire.WireError:
        return
    assert tick is None or type(tick) is int


@FAST
@given(st.integers(-10**18 + 1, 10**18 - 1), st.lists(st.from_regex(r"\A[a-z]{1,8}=[a-z0-9]{0,8}\Z"), max_size=4))
def test_a_tick_parameter_round_trips_among_others(tick: int, others: list[str]) -> None:
    assert wire.parse_query_tick(";".join([*others, f"tick={tick}"])) == tick


@FAST
@given(st.text(max_size=40).filter(lambda v: wire.QUERY_TICK.match(v) is None))
def test_a_bad_tick_parameter_is_refused(value: str) -> None:
    with pytest.raises(wire.WireError):
        wire.parse_query_tick(f"tick={value}")


@pytest.mark.parametrize("params", ["tick=abc", "tick=", "tick", "tick=1.5", "tick=--3", "tick=+3", "tick=²",
                                    "tick=١٢", "tick=0x10", "tick=1e3", "tick=" + "9" * 30,
                                    "tick=1;" + "pad=x;" * 60])
def test_the_injectors_bad_selectors_are_refused(params: str) -> None:
    with pytest.raises(wire.WireError):
        wire.parse_query_tick(params)


@FAST
@given(rids, st.sampled_from(["lab", "robot", "alive", "r00", "a_b-9"]))
def test_every_robot_key_names_its_robot(rid: str, swarm: str) -> None:
    k = wire.Keys(swarm)
    for key in (k.sense(rid), k.act(rid), k.genome(rid), k.alive_robot(rid), k.observe_robot(rid)):
        assert k.robot_of(key) == rid


@FAST
@given(st.text(max_size=120))
def test_any_key_gives_a_robot_id_or_a_wire_error(key: str) -> None:
    try:
        rid = wire.Keys("s").robot_of(key)
    except wire.WireError:
        return
    assert wire.ROBOT_ID.match(rid)


@FAST
@given(st.text(max_size=70).filter(lambda s: "/" not in s and not wire.ROBOT_ID.match(s)))
def test_a_key_without_a_valid_robot_id_is_refused(chunk: str) -> None:
    k = wire.Keys("s")
    for key in (k.alive_robot(chunk), k.act(chunk), "asico/other/robot/r00/act"):
        with pytest.raises(wire.WireError):
            k.robot_of(key)


def test_keys_live_under_the_swarm_prefix_and_name_their_robot() -> None:
    k = wire.Keys("lab-1")
    assert k.sense("r07") == "asico/lab-1/robot/r07/sense"
    assert k.robot_of(k.act("r07")) == "r07" and k.robot_of(k.alive_robot("r12")) == "r12"
    with pytest.raises(ValueError):
        wire.Keys("bad/name")
    assert wire.robot_id(3, 20) == "r03" and wire.robot_id(3, 1000) == "r003"
    assert wire.parse_query_tick("tick=41") == 41 and wire.parse_query_tick("from=r1;tick=-1") == -1
    assert wire.parse_query_tick("") is None
    with pytest.raises(wire.WireError):
        wire.parse_query_tick("tick=abc")


@FAST
@given(data=st.data(), field=st.sampled_from(sorted(MESSAGES["sense"][3])), value=values)
def test_the_fast_sense_decoder_never_accepts_what_the_checked_one_refuses(data: st.DataObject, field: str,
                                                                           value: Any) -> None:
    """decode_sense takes a one-pass path for the usual frame; on any map it must give what the
    field-by-field checks give, or step aside (None) for them."""
    o = _map("sense", data.draw)
    assert wire._sense_fast(o) is not None  # a well-formed frame takes the fast path
    if data.draw(st.booleans()):
        o[field] = value  # often of a wrong type or out of range
    fast = wire._sense_fast(o)
    if fast is not None:
        assert _same(fast, wire._sense_checked(o))
    else:  # the checked path decides: a frame the fast path declined is either refused or merely unusual
        try:
            wire._sense_checked(o)
        except wire.WireError:
            pass


def test_robot_ids_and_ticks_are_ascii_and_end_where_they_end() -> None:
    """A trailing newline passed `$`; int() reads Arabic-Indic digits: neither may name a robot."""
    assert wire.ROBOT_ID.match("r00\n") is None and wire.QUERY_TICK.match("12\n") is None
    for bad in ("r\u0661", "r\u00b2"):
        with pytest.raises(ValueError):
            wire.robot_index(bad)
        with pytest.raises(ValueError):
            wire.parse_robot_ids(bad, 20)
    assert wire.robot_index("r07") == 7 and wire.parse_robot_ids("r01-r02", 20) == ["r01", "r02"]


def test_a_reversed_robot_range_says_it_is_reversed() -> None:
    with pytest.raises(ValueError, match=r"'r05-r01': a range goes from low to high \(r01-r05\)"):
        wire.parse_robot_ids("r05-r01", 10)


def test_a_robot_given_twice_is_refused() -> None:
    """`--ids r00,r00` ran r00 once and was labelled "robots r00,r00"; as `--seeds 1,1`, it is a mistake."""
    for text, twice in (("r00,r00", "r00"), ("r01-r04,r03", "r03"), ("2,r00-r02", "r02")):
        with pytest.raises(ValueError, match=f"{twice} is given twice"):
            wire.parse_robot_ids(text, 10)
    assert wire.parse_robot_ids("r03,r00-r01", 10) == ["r00", "r01", "r03"]


def test_a_frame_without_the_checkpoint_mark_is_not_a_checkpoint_and_a_plain_one_leaves_it_out() -> None:
    """Optional, so a world in another language may leave it out; left out by ours when false, since
    every tick's frames are the runtime's hot path."""
    plain = wire.Sense("r01", 7, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, [])
    assert "checkpoint" not in msgpack.unpackb(wire.encode_sense(plain))
    assert wire.decode_sense(wire.encode_sense(plain)).checkpoint is False
    marked = wire.Sense("r01", 7, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, [], checkpoint=True)
    assert wire.decode_sense(wire.encode_sense(marked)).checkpoint is True
