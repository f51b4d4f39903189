"""A genome query over real Zenoh sessions reaches the robot whose key it names, whatever else serves that
key: docs/protocol.md promises that a second queryable on a peer's key can add bad replies but cannot
hide the real one."""

from __future__ import annotations

import json
import threading
import time

import zenoh

from swarm.endpoints import free_ports
from swarm.zenoh_transport import ZenohTransport

KEY = "asico/q/robot/r01/genome"
TIMEOUT = 2.0  # seconds a query waits: loopback replies take milliseconds; generous for a loaded CI machine
SETTLE = 20.0  # seconds at most for three peers on loopback to connect and learn each other's queryables


def peer(listen: int, *connect: int) -> zenoh.Config:
    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("scouting/multicast/enabled", False),
                       ("listen/endpoints", [f"tcp/127.0.0.1:{listen}"]),
                       ("connect/endpoints", [f"tcp/127.0.0.1:{p}" for p in connect])):
        conf.insert_json5(key, json.dumps(value))
    return conf


def test_a_queryable_declared_complete_on_a_peers_key_does_not_hide_the_real_one() -> None:
    """Zenoh's default target, BEST_MATCHING, asks only the nearest queryable declared `complete` when
    there is one: an impostor declaring one so on a robot's genome key took every query."""
    p_real, p_asker, p_fake = free_ports(3)  # distinct: three draws of free_port() could give one port twice
    real = zenoh.open(peer(p_real))
    asker = ZenohTransport(peer(p_asker, p_real))
    fake = zenoh.open(peer(p_fake, p_real, p_asker))
    try:
        _held = [real.declare_queryable(KEY, lambda q: q.reply(q.key_expr, b"real")),
                   fake.declare_queryable(KEY, lambda q: q.reply(q.key_expr, b"fake"), complete=True)]
        end, got = time.monotonic() + SETTLE, []
        while time.monotonic() < end and len(got) < 2:  # until both routes are known (the fake's may come first)
            got = sorted(r.ok for r in asker.get(KEY + "?tick=3", TIMEOUT))
        assert got == [b"fake", b"real"]
        replies, done = [], threading.Event()
        asker.query(KEY + "?tick=3", TIMEOUT, lambda r: replies.append(r.ok), done.set)
        assert done.wait(TIMEOUT + 1.0) and sorted(replies) == [b"fake", b"real"]
    finally:
        asker.close()
        fake.close()
        real.close()
