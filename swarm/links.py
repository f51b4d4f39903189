"""Which of the endpoints a process dials it holds no link to yet: a robot declares itself only once it
is linked with every endpoint it dials (or after a while), since a peer it meets at the run's first tick
over a link still being opened leaves that meeting's genome query unanswered, and the run forks.

Zenoh reports a link by the address it reached (`tcp/127.0.0.1:7447`), a dialled endpoint by what was
given (`tcp/localhost:7447#iface=lo`): they are compared by protocol, port and resolved address.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterable

from swarm.zenoh_config import endpoint_parts

LOOPBACK = frozenset({"127.0.0.1", "::1"})  # what Zenoh reports a link dialled to 0.0.0.0 or :: by


def _addresses(host: str, port: str) -> frozenset[str]:
    """Every address its host resolves to, and the host as written (all a name that resolves to none has)."""
    if not port.isdigit():  # a unix socket's path, say
        return frozenset({host})
    try:
        infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):
        return frozenset({host})
    addresses = {host, *(str(info[4][0]) for info in infos)}
    if any(_unspecified(a) for a in addresses):  # a dial to 0.0.0.0 or :: reaches this host: Zenoh reports it
        addresses |= LOOPBACK  # by its loopback address (tcp/127.0.0.1:7447, tcp/[::1]:7447)
    return frozenset(addresses)


def _unspecified(address: str) -> bool:
    try:
        return ipaddress.ip_address(address).is_unspecified
    except ValueError:
        return False


def _parts(locator: str) -> tuple[str, str, str]:
    protocol, host, port = endpoint_parts(locator)
    return protocol.lower(), host, port


class DialTargets:
    """The endpoints a session dials, resolved once, against the links it holds."""

    def __init__(self, endpoints: Iterable[str]):
        self.endpoints = list(endpoints)
        self._wanted = [(e, protocol, port, _addresses(host, port))
                        for e, (protocol, host, port) in ((e, _parts(e)) for e in self.endpoints)]

    def unlinked(self, link_destinations: Iterable[str]) -> list[str]:
        """The endpoints no link reaches, in the order given."""
        reached = [_parts(d) for d in link_destinations]
        return [e for e, protocol, port, addresses in self._wanted
                if not any(got_protocol == protocol and got_port == port and got_host in addresses
                           for got_protocol, got_host, got_port in reached)]
