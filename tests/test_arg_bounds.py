"""Bounds of what a user gives: brain parameters, a seed, and how the Zenoh flags make endpoints (each check
here was removed by a mutation audit's mutant and nothing failed)."""

import argparse
from typing import Any

import pytest

from swarm.argtypes import seed
from swarm.endpoints import Network
from swarm.params import BrainParams, ParamsError


@pytest.mark.parametrize("raw, message", [
    ({"maturity_age": 600, "max_age": 600}, "need 0 <= maturity_age < max_age (maturity_age=600, max_age=600)"),
    ({"lifespan_jitter": 1.0}, "lifespan_jitter must be in [0, 1) (lifespan_jitter=1.0)"),
    ({"crossover_spread": 0.5}, "crossover_spread must be in (0, 0.5)"),
    ({"crossover_spread": 0.0}, "crossover_spread must be in (0, 0.5)"),
    ({"energy_initial": 300.0, "energy_max": 299.0}, "need 0 < energy_initial <= energy_max"),
    ({"max_age": 1.5}, "max_age must be an integer, got 1.5"),
])
def test_brain_parameters_out_of_their_bounds_are_refused_with_the_reason(raw: dict[str, Any], message: str) -> None:
    with pytest.raises(ParamsError) as err:
        BrainParams.from_dict(raw)
    assert message in str(err.value)


def test_brain_parameters_at_their_bounds_are_taken() -> None:
    p = BrainParams.from_dict({"maturity_age": 599, "max_age": 600.0, "lifespan_jitter": 0.999,
                               "crossover_spread": 0.49, "energy_initial": 600.0, "energy_max": 600.0})
    assert p.max_age == 600 and type(p.max_age) is int and p.maturity_age == 599


@pytest.mark.parametrize("text", ["-1", "1.5", "x", ""])
def test_a_seed_is_a_non_negative_integer(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        seed(text)
    assert seed("0") == 0 and seed("42") == 42


def test_a_world_listening_on_every_address_is_dialled_on_the_loopback() -> None:
    net = Network(world_listen=("tcp/0.0.0.0:7447", "tcp/10.0.0.5:7448")).resolved()
    assert net.world_listen == ("tcp/0.0.0.0:7447", "tcp/10.0.0.5:7448")
    assert net.connect == ("tcp/127.0.0.1:7447", "tcp/10.0.0.5:7448")
    given = Network(world_listen=("tcp/0.0.0.0:7447",), connect=("tcp/192.0.2.7:7447",)).resolved()
    assert given.connect == ("tcp/192.0.2.7:7447",)  # a connect given is kept as it is
    # no world of this launcher to dial (a robots part; clients of the user's own router): -c FILE or --cfg decides
    assert Network().resolved(starts_world=False).connect == ()
    assert Network(zenoh_flags=("--mode", "client", "--config", "client.json5")).resolved().connect == ()
    assert Network(router=True).resolved(starts_world=False).connect != ()  # its own router, on this host


@pytest.mark.parametrize("flags, client", [(("--mode", "client"), True), (("--mode", "peer"), False), ((), False),
                                           (("--lease-ms", "2000", "--mode", "client"), True)])
def test_only_mode_client_or_a_router_makes_the_processes_clients(flags: tuple[str, ...], client: bool) -> None:
    net = Network(world_listen=("tcp/127.0.0.1:7447",), zenoh_flags=flags).resolved()
    assert net.client is client
    assert ("--listen" in net.world_flags()) is not client  # a client dials its router, a peer listens
    assert Network(zenoh_flags=flags, router=True).client
