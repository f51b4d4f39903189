"""A node process's stop signals (swarm.processes._serve), with the node on the in-memory transport: a SIGTERM
that comes while the node is still being built stops it as soon as it runs, and one during its run stops it."""

from __future__ import annotations

import argparse
import asyncio
import os
import signal

import pytest

from swarm import processes, zenoh_config, zenoh_transport
from swarm.transport import MemoryBus, MemoryTransport, Transport

ENDS = 5.0  # s for a stopped node to end: it ends on the loop's next turn; only a lost stop reaches this


class WaitingNode:
    """A node whose run waits for its stop, as a robot's and a world's do."""

    def __init__(self) -> None:
        self.stopped = asyncio.Event()
        self.stops = 0

    def stop(self) -> None:
        self.stops += 1
        self.stopped.set()

    async def run(self) -> str:
        await asyncio.wait_for(self.stopped.wait(), ENDS)
        return "stopped"


@pytest.fixture
def memory_sessions(monkeypatch: pytest.MonkeyPatch) -> None:
    """_serve's Zenoh session is an in-memory one: the signals are what is under test, not Zenoh."""
    bus = MemoryBus()
    monkeypatch.setattr(zenoh_config, "config_from_args", lambda args: None)
    monkeypatch.setattr(zenoh_transport, "ZenohTransport", lambda config: MemoryTransport(bus))


def serve(factory) -> str:  # noqa: ANN001 - a node factory of the test's
    async def go() -> str:
        return await asyncio.wait_for(processes._serve(factory, argparse.Namespace()), 2 * ENDS)

    return asyncio.run(go())


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_while_the_node_is_being_built_stops_it_once_it_runs(memory_sessions: None,
                                                                        sig: signal.Signals) -> None:
    nodes: list[WaitingNode] = []

    def factory(transport: Transport) -> WaitingNode:
        os.kill(os.getpid(), sig)  # handled on the loop, which runs again only once the node is there
        nodes.append(WaitingNode())
        return nodes[0]

    assert serve(factory) == "stopped" and nodes[0].stops == 1


def test_a_stop_signal_during_the_run_stops_the_node(memory_sessions: None) -> None:
    nodes: list[WaitingNode] = []

    class SignalledNode(WaitingNode):
        async def run(self) -> str:
            asyncio.get_running_loop().call_later(0.05, os.kill, os.getpid(), signal.SIGTERM)
            return await super().run()

    def factory(transport: Transport) -> WaitingNode:
        nodes.append(SignalledNode())
        return nodes[0]

    assert serve(factory) == "stopped" and nodes[0].stops == 1
