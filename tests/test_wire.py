import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm import wire

DECODERS = [wire.decode_sense, wire.decode_act, wire.decode_public, wire.decode_status, wire.decode_world,
            wire.decode_control]


def sample_sense():
    return wire.Sense("r03", 12, 1.5, 2.25, -0.5, (1, 0, 2, 0), 33.0, True, 2, 4.5, ["r01", "r07"])


def test_every_message_round_trips_exactly():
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


def test_floats_travel_bit_for_bit():
    x = math.nextafter(0.1, 1.0)
    assert wire.decode_act(wire.encode_act(wire.Act("r00", 0, x, 1))).turn == x


def _raw(d):
    return msgpack.packb(d, use_bin_type=True)


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1\xff\x00", "not msgpack"),
    (_raw([1, 2, 3]), "not a map"),
    (_raw({"v": 2, "t": "act"}), "protocol version"),
    (_raw({"v": 1, "robot": "r00", "tick": 1, "turn": float("nan"), "tool": 1}), "out of range"),
    (_raw({"v": 1, "robot": "r00", "tick": 1, "turn": float("inf"), "tool": 1}), "out of range"),
    (_raw({"v": 1, "robot": "r00", "tick": 1, "turn": 0.1, "tool": 7}), "out of range"),
    (_raw({"v": 1, "robot": "../x", "tick": 1, "turn": 0.1, "tool": 1}), "bad robot id"),
    (_raw({"v": 1, "robot": "r00", "tick": True, "turn": 0.1, "tool": 1}), "bool"),
    (_raw({"v": 1, "robot": "r00", "turn": 0.1, "tool": 1}), "missing"),
    (b"\x00" * (wire.MAX_SMALL + 1), "cap"),
])
def test_bad_act_payloads_are_refused_with_a_reason(payload, reason):
    with pytest.raises(wire.WireError, match=reason):
        wire.decode_act(payload)


def test_arrays_must_match_their_shape_and_dtype():
    good = wire.pack_array(np.arange(4.0))
    assert wire.unpack_array(good, "x").tolist() == [0.0, 1.0, 2.0, 3.0]
    for bad in [dict(good, shape=[5]), dict(good, dtype="object"), dict(good, data=b"123"),
                dict(good, shape=[-1]), {"dtype": "<f8"}]:
        with pytest.raises(wire.WireError):
            wire.unpack_array(bad, "x")


def test_a_genome_of_the_wrong_length_or_with_nan_is_refused():
    g = np.zeros(90)
    raw = wire.encode_public(wire.PublicState("r01", 3, g, 1.0, "r1.0"))
    with pytest.raises(wire.WireError):
        wire.decode_public(raw, genes=91)
    g[5] = np.nan
    with pytest.raises(wire.WireError):
        wire.decode_public(wire.encode_public(wire.PublicState("r01", 3, g, 1.0, "r1.0")), genes=90)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_only_ever_raise_wire_errors(data):
    for decode in DECODERS:
        try:
            decode(data)
        except wire.WireError:
            pass


json_like = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=10), children, max_size=6),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "t", "robot", "tick", "turn", "tool", "x", "y", "heading", "met",
                                        "quadrants", "dirt", "genome", "utility", "cmd", "pos", "robots"]),
                       json_like, max_size=12))
def test_valid_msgpack_with_a_wrong_schema_only_raises_wire_errors(d):
    d.setdefault("v", 1)
    raw = msgpack.packb(d, use_bin_type=True)
    for decode in DECODERS:
        try:
            decode(raw)
        except wire.WireError:
            pass


def test_keys_live_under_the_swarm_prefix_and_name_their_robot():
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
