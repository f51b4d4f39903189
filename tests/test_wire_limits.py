"""The wire format's stated limits (docs/protocol.md), each at the limit and one past it: a decoder takes
the first and refuses the second with a WireError (tests/test_wire.py holds the round trips and the
property tests)."""

import dataclasses
import math
from typing import Any

import msgpack
import numpy as np
import pytest

from swarm import wire


def _raw(d: dict[str, Any]) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _act(**changes: Any) -> bytes:
    return _raw({"v": 1, "t": "act", "robot": "r00", "tick": 1, "turn": 0.1, "tool": 1, **changes})


@pytest.mark.parametrize("tool", [1, 2])
def test_an_act_takes_tool_1_sweep_or_2_vacuum(tool: int) -> None:
    assert wire.decode_act(_act(tool=tool)).tool == tool


@pytest.mark.parametrize("tool", [0, 3, -1])
def test_an_act_with_a_tool_other_than_1_or_2_is_refused(tool: int) -> None:
    with pytest.raises(wire.WireError, match="'tool'=.* out of range"):
        wire.decode_act(_act(tool=tool))


@pytest.mark.parametrize("turn", [10.0, -10.0, 10])
def test_an_act_takes_a_turn_of_up_to_ten_either_way(turn: float) -> None:
    assert wire.decode_act(_act(turn=turn)).turn == turn


@pytest.mark.parametrize("turn", [11.0, -11.0, 11, math.nextafter(10.0, math.inf), math.nextafter(-10.0, -math.inf)])
def test_an_act_with_a_turn_beyond_ten_either_way_is_refused(turn: float) -> None:
    with pytest.raises(wire.WireError, match="'turn'=.* out of range"):
        wire.decode_act(_act(turn=turn))


def _sense(heading: float) -> dict[str, Any]:
    frame = wire.Sense("r01", 7, 1.5, 1.5, 0.0, (0, 0, 0, 0), 0.0, False, 0, 0.0, [])
    return dict(msgpack.unpackb(wire.encode_sense(frame)), heading=heading)


@pytest.mark.parametrize("heading", [4.0, -4.0])
def test_a_sense_takes_a_heading_of_up_to_four_either_way(heading: float) -> None:
    assert wire.decode_sense(_raw(_sense(heading))).heading == heading


@pytest.mark.parametrize("heading", [5.0, -5.0, math.nextafter(4.0, math.inf)])
def test_a_sense_heading_beyond_four_is_refused_by_the_checked_decoder_too(heading: float) -> None:
    """The fast path steps aside (None) for it; the field-by-field decoder it falls back to must refuse it."""
    o = _sense(heading)
    assert wire._sense_fast(o) is None
    with pytest.raises(wire.WireError, match="'heading'=.* out of range"):
        wire._sense_checked(o)
    with pytest.raises(wire.WireError, match="'heading'=.* out of range"):
        wire.decode_sense(_raw(o))


def _public(individual: str) -> bytes:
    return wire.encode_public(wire.PublicState("r01", 3, np.zeros(4), 1.0, individual))


def test_an_individual_name_of_128_characters_is_taken_and_one_of_129_is_refused() -> None:
    assert wire.decode_public(_public("x" * 128)).individual == "x" * 128
    with pytest.raises(wire.WireError, match="individual name too long"):
        wire.decode_public(_public("x" * 129))


def test_an_array_of_rank_4_is_taken_and_one_of_rank_5_is_refused() -> None:
    assert wire.unpack_array(wire.pack_array(np.zeros((1, 2, 1, 2))), "x").shape == (1, 2, 1, 2)
    with pytest.raises(wire.WireError, match="bad shape"):
        wire.unpack_array(wire.pack_array(np.zeros((1, 2, 1, 2, 1))), "x")


@pytest.mark.parametrize("dtype", ["<f8", "|b1"])
def test_an_empty_array_with_a_dimension_over_a_million_is_refused(dtype: str) -> None:
    """Its count (0) passed, and numpy's reshape raised a ValueError where every caller catches WireError."""
    assert wire.unpack_array({"dtype": dtype, "shape": [0, 10**6, 10**6, 10**6], "data": b""}, "x").size == 0
    for shape in ([0, 10**6 + 1], [0, 2**62], [0, 2**63, 2], [2**62, 0]):
        with pytest.raises(wire.WireError, match="bad shape"):
            wire.unpack_array({"dtype": dtype, "shape": shape, "data": b""}, "x")


def test_a_world_frame_of_its_last_tick_is_taken_and_one_past_its_steps_is_refused() -> None:
    frame = wire.WorldFrame(100, 100, 1.0, 16, 4, 4, ["r00"], np.zeros((1, 2)), np.ones(1, dtype=bool))
    assert wire.decode_world(wire.encode_world(frame)).tick == 100
    with pytest.raises(wire.WireError, match="'tick'=101 out of range"):
        wire.decode_world(wire.encode_world(dataclasses.replace(frame, tick=101)))


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_world_frame_takes_the_two_modes(mode: str) -> None:
    frame = wire.WorldFrame(5, 100, 1.0, 16, 4, 4, ["r00"], np.zeros((1, 2)), np.ones(1, dtype=bool), mode=mode)
    assert wire.decode_world(wire.encode_world(frame)).mode == mode


@pytest.mark.parametrize("mode", ["x", "", "Lockstep"])
def test_a_world_frame_of_another_mode_is_refused(mode: str) -> None:
    frame = wire.WorldFrame(5, 100, 1.0, 16, 4, 4, ["r00"], np.zeros((1, 2)), np.ones(1, dtype=bool), mode=mode)
    with pytest.raises(wire.WireError, match="unknown mode"):
        wire.decode_world(wire.encode_world(frame))


def _status(counters: int) -> bytes:
    return wire.encode_status(wire.Status("r01", 100, None, 250.0, 3, 1, 0, 0, np.zeros(4),
                                          {f"c{i}": i for i in range(counters)}))


def test_a_status_of_64_counters_is_taken_and_one_of_65_is_refused() -> None:
    assert len(wire.decode_status(_status(64)).counters) == 64
    with pytest.raises(wire.WireError, match="counters must map names to integers"):
        wire.decode_status(_status(65))
