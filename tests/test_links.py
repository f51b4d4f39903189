"""A robot declares itself only once it is linked with every endpoint it dials (swarm/links.py): the
endpoints matched against Zenoh's links, a real session's links, and the robot's wait over a scripted
transport (a link that comes late, one that never comes, a stop while waiting)."""

from __future__ import annotations

import asyncio
import json
import time

import pytest

from swarm import wire
from swarm.brain import Body, Brains
from swarm.endpoints import free_port, free_ports
from swarm.links import DialTargets
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.transport import MemoryBus, MemoryTransport
from worldsim.scenario import Scenario

KEYS = wire.Keys("default")
WAIT = 5.0  # s at most for what the in-memory bus does in well under 1 ms: only a hang hits it


def test_an_endpoint_is_reached_by_a_link_to_its_resolved_address_on_its_port_and_protocol() -> None:
    dialled = DialTargets(["tcp/localhost:7447", "tcp/127.0.0.1:7448#iface=lo", "TLS/127.0.0.1:7449?prio=1",
                           "tcp/[::1]:7450", "unixsock-stream//tmp/w.sock"])
    assert dialled.unlinked([]) == dialled.endpoints
    assert dialled.unlinked(["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "tls/127.0.0.1:7449", "tcp/[::1]:7450",
                             "unixsock-stream//tmp/w.sock"]) == []
    # another port, another protocol, another address: none of them reaches it
    assert dialled.unlinked(["tcp/127.0.0.1:7446", "tls/127.0.0.1:7448", "tcp/127.0.0.2:7449", "tcp/[::2]:7450",
                             "unixsock-stream//tmp/x.sock"]) == dialled.endpoints


def test_a_name_that_does_not_resolve_is_matched_as_written() -> None:
    dialled = DialTargets(["tcp/no-such-host.invalid:7447"])
    assert dialled.unlinked(["tcp/127.0.0.1:7447"]) == ["tcp/no-such-host.invalid:7447"]
    assert dialled.unlinked(["tcp/no-such-host.invalid:7447"]) == []


def test_a_zenoh_session_reports_the_endpoint_it_dials_unlinked_until_its_listener_is_up() -> None:
    from swarm.zenoh_transport import ZenohTransport
    zenoh = pytest.importorskip("zenoh")

    def config(key: str, endpoint: str) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5(key, json.dumps([endpoint]))
        conf.insert_json5("connect/retry", "{period_init_ms: 100, period_max_ms: 200, period_increase_factor: 2}")
        return conf

    port = free_port()
    endpoint = f"tcp/localhost:{port}"
    dialler = ZenohTransport(config("connect/endpoints", endpoint))
    listener = None
    try:
        assert dialler.unlinked() == [endpoint]
        listener = ZenohTransport(config("listen/endpoints", f"tcp/127.0.0.1:{port}"))
        end = time.monotonic() + 10.0  # the dial is retried every 0.2 s at most: 10 s is only a hang's
        while dialler.unlinked() and time.monotonic() < end:
            time.sleep(0.05)
        assert dialler.unlinked() == []
        assert listener.unlinked() == []  # it dials no one
    finally:
        dialler.close()
        if listener is not None:
            listener.close()


class Unlinked(MemoryTransport):
    """The in-memory transport, with the links of a session still dialling: `missing` until `linked` is set."""

    def __init__(self, bus: MemoryBus, missing: list[str]):
        super().__init__(bus)
        self.missing = missing
        self.linked = False
        self.looks = 0

    def unlinked(self) -> list[str]:
        self.looks += 1
        return [] if self.linked else list(self.missing)


def robot(clean: Scenario, transport: MemoryTransport, **cfg: object) -> RobotNode:
    brains = Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1)
    return RobotNode(transport, brains, RobotConfig(rid="r00", world_timeout=60, **cfg))


def tokens(bus: MemoryBus) -> list[str]:
    with bus.lock:
        return [key for key, _ in bus.tokens]


def test_a_robot_declares_itself_only_once_it_is_linked_with_what_it_dials(clean: Scenario) -> None:
    bus = MemoryBus()
    transport = Unlinked(bus, ["tcp/127.0.0.1:7447"])
    node = robot(clean, transport, link_wait=60.0)

    async def go() -> tuple[list[str], list[str]]:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(0.5)  # 25 looks at the links (every 0.02 s)
        before = tokens(bus)
        transport.linked = True
        await asyncio.sleep(0.2)  # ten looks more: the one that sees the link, then the token
        after = tokens(bus)
        node.stop()
        await asyncio.wait_for(task, WAIT)
        return before, after

    before, after = asyncio.run(go())
    assert KEYS.alive_robot("r00") not in before and transport.looks > 5
    assert KEYS.alive_robot("r00") in after


def test_a_robot_joins_without_a_link_that_does_not_come_and_says_so(
        clean: Scenario, capsys: pytest.CaptureFixture[str]) -> None:
    bus = MemoryBus()
    transport = Unlinked(bus, ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449",
                               "tcp/127.0.0.1:7450"])
    # 2 s: a look 0.15 s in is well within it even for a test process descheduled for over a second (a loaded
    # machine); with 0.3 s, one paused 0.2 s at that look saw the robot joined already
    node = robot(clean, transport, link_wait=2.0)

    async def go() -> tuple[list[str], list[str]]:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(0.15)  # s: early in the wait
        waiting = tokens(bus)
        end = asyncio.get_running_loop().time() + 2.0 + WAIT  # the wait, then WAIT for the token
        while KEYS.alive_robot("r00") not in tokens(bus) and asyncio.get_running_loop().time() < end:
            await asyncio.sleep(0.05)  # s between looks at the bus
        joined = tokens(bus)
        node.stop()
        await asyncio.wait_for(task, WAIT)
        return waiting, joined

    waiting, joined = asyncio.run(go())
    assert KEYS.alive_robot("r00") not in waiting and KEYS.alive_robot("r00") in joined
    err = capsys.readouterr().err
    assert ("r00: no link to tcp/127.0.0.1:7447, tcp/127.0.0.1:7448, tcp/127.0.0.1:7449 and 1 more after 2 s"
            in err)


def test_a_robot_stopped_while_it_waits_for_its_links_ends_without_declaring_itself(clean: Scenario) -> None:
    bus = MemoryBus()
    node = robot(clean, Unlinked(bus, ["tcp/127.0.0.1:7447"]), link_wait=60.0)

    async def go() -> list[str]:
        task = asyncio.create_task(node.run())
        await asyncio.sleep(0.3)  # well into the wait (60 s)
        waiting = tokens(bus)
        node.stop()
        await asyncio.wait_for(task, WAIT)  # the stop ends the wait, not its 60 s
        return waiting

    assert KEYS.alive_robot("r00") not in asyncio.run(go())
    assert tokens(bus) == []


def test_a_robot_that_never_sees_a_world_gives_up_while_it_waits_for_its_link(clean: Scenario) -> None:
    """A robot of a mesh starting waits up to a minute for its links, but a world it never sees is given up on
    after --world-timeout all the same (1 s here; the watch looks every 0.25 s)."""
    bus = MemoryBus()
    brains = Brains([0], BrainParams(), Body.of(clean.with_overrides(robots=1)), 1)
    node = RobotNode(Unlinked(bus, ["tcp/127.0.0.1:7447"]), brains,
                     RobotConfig(rid="r00", world_timeout=1, link_wait=60.0))

    async def go() -> None:
        await asyncio.wait_for(node.run(), WAIT)

    asyncio.run(go())
    assert node.gave_up


def test_an_endpoint_of_the_unspecified_address_is_reached_by_a_link_to_loopback() -> None:
    """A dial to tcp/0.0.0.0 or tcp/[::] reaches this host, and Zenoh reports the link by its loopback address:
    `swarm run -l tcp/[::]:PORT` gives its robots that endpoint, and each waited its 60 s in vain."""
    dialled = DialTargets(["tcp/0.0.0.0:7447", "tcp/[::]:7448"])
    assert dialled.unlinked(["tcp/127.0.0.1:7447", "tcp/[::1]:7448"]) == []
    assert dialled.unlinked(["tcp/127.0.0.1:7446", "tcp/[::1]:7449"]) == dialled.endpoints


def test_a_zenoh_client_is_linked_once_it_holds_a_link_to_one_of_the_routers_it_dials() -> None:
    """A client opens one session, to the first router it reaches: the others are never linked, and a robot
    given two routers (-e A -e B --mode client) waited its --link-wait and said it had no link to B."""
    from swarm.zenoh_transport import ZenohTransport
    zenoh = pytest.importorskip("zenoh")

    def config(mode: str, key: str, endpoints: list[str]) -> zenoh.Config:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5(key, json.dumps(endpoints))
        return conf

    ports = free_ports(2)
    routers = [ZenohTransport(config("router", "listen/endpoints", [f"tcp/127.0.0.1:{p}"])) for p in ports]
    client = ZenohTransport(config("client", "connect/endpoints", [f"tcp/127.0.0.1:{p}" for p in ports]))
    try:
        end = time.monotonic() + 10.0
        while client.unlinked() and time.monotonic() < end:
            time.sleep(0.05)
        assert client.unlinked() == [] and len(list(client.session.info.links())) == 1
    finally:
        client.close()
        for r in routers:
            r.close()
