"""Where the parts of a run meet: the world's port, the endpoints each process listens on and dials,
and the Zenoh flags each child of `swarm run` gets (swarm/zenoh_config.py turns those into a config).
"""

from __future__ import annotations

import random
import socket
from dataclasses import dataclass
from pathlib import Path

FIRST_CHOSEN_PORT = 20000  # free_port draws from here up to the ephemeral range (clear of the usual 7447)
GOSSIP_WITHOUT_DIALS = "scouting/gossip/autoconnect:{peer: [], router: []}"  # a robot of the launcher's own mesh


class LaunchError(RuntimeError):
    """A run that cannot start or go on; `status` is the exit status `swarm run` gives for it."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status


def free_port() -> int:
    """A port free now, for a world started a moment later. Drawn below the kernel's ephemeral range:
    a port the kernel hands out itself (to the robots' `:0` listeners, to every outgoing connection)
    could be taken in the second before the world binds it; one below is taken only by a bind that
    names it."""
    return free_ports(1)[0]


def free_ports(count: int, taken: frozenset[int] = frozenset()) -> list[int]:
    """`count` distinct ports free now, none of them in `taken`, drawn as free_port draws one."""
    held = HeldPorts(count, taken)
    held.close()
    return list(held.ports)


class HeldPorts:
    """`count` distinct ports below the ephemeral range (none of `taken`), bound here and held until close().

    A whole swarm's robots bind theirs one by one over some seconds as they start; meanwhile another
    launcher drawing its own could take one. Its draw binds plainly, and a plain bind fails on a port bound
    here; a robot's own listener still binds its port, since the socket held allows reuse (set after the
    plain bind that found the port free) and never listens, and Zenoh's listeners ask for reuse too."""

    def __init__(self, count: int = 0, taken: frozenset[int] = frozenset()) -> None:
        low = _ephemeral_low()
        rng = random.SystemRandom()
        self._sockets: list[socket.socket] = []
        ports: list[int] = []
        for _ in range(64 + 2 * count):
            if len(ports) == count:
                break
            # below the ephemeral range; a host whose range starts lower gets the kernel's, checked once bound
            port = rng.randrange(FIRST_CHOSEN_PORT, low) if low > FIRST_CHOSEN_PORT + 64 + count else 0
            try:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            except OSError as exc:
                self.close()
                raise LaunchError(f"cannot open a socket to draw a port ({exc.strerror}): for {count} robot "
                                  "processes, raise the limit of open files (ulimit -n)") from None
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                s.close()
                continue
            bound = s.getsockname()[1]
            if bound in taken or bound in ports:
                s.close()
                continue
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sockets.append(s)
            ports.append(bound)
        self.ports = tuple(ports)
        if len(ports) < count:
            self.close()
            if count == 1:
                raise LaunchError("no free TCP port on 127.0.0.1 for the world; give it one with -l tcp/127.0.0.1:PORT")
            raise LaunchError(f"no {count} free TCP ports on 127.0.0.1 from {FIRST_CHOSEN_PORT} to {low} for the "
                              "robots' own; free some, or give --robot-listen tcp/localhost:0 (a mesh by gossip)")

    def close(self) -> None:
        for s in self._sockets:
            s.close()
        self._sockets.clear()

    def __enter__(self) -> HeldPorts:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):  # not Linux: the usual IANA range starts here
        return 49152


@dataclass(frozen=True)
class Network:
    """Where the parts of a run meet: the zenoh endpoints and flags of `swarm run`."""

    world_listen: tuple[str, ...] = ()  # default: tcp/127.0.0.1:<a free port>
    connect: tuple[str, ...] = ()  # where robots connect (default: the world's listen endpoints)
    robot_listen: str = "tcp/127.0.0.1:0"  # across hosts: tcp/<this host's address>:0
    zenoh_flags: tuple[str, ...] = ()  # -c FILE, --cfg KEY:VALUE, --lease-ms, --mode: for every child
    router: bool = False  # a Zenoh router on world_listen, the world and every robot its clients
    tls_dir: Path | None = None  # mutual TLS: DIR/ca.pem and DIR/<process name>/{cert,key}.pem

    def resolved(self, world_port: int | None = None, starts_world: bool = True) -> Network:
        """The endpoints made definite: with no -l, the world listens on loopback on `world_port` (a port the
        caller holds) or a free one drawn here. With no -e, the children dial the world's (or --router's) listen
        endpoints only where this launcher starts that world (`starts_world`) and it is their peer, or starts the
        router: a robots part, or clients of a router of the user's, dial what -c FILE or --cfg names (a
        --connect would replace it, and a world or router on another host is never on this loopback port)."""
        scheme = "tls" if self.tls_dir else "tcp"
        listen = self.world_listen or (f"{scheme}/127.0.0.1:{world_port or free_port()}",)
        ours = self.router or (starts_world and not self.client)
        connect = self.connect or (tuple(e.replace("0.0.0.0", "127.0.0.1") for e in listen) if ours else ())
        robot_listen = self.robot_listen.replace("tcp/", "tls/", 1) if self.tls_dir else self.robot_listen
        return Network(listen, connect, robot_listen, self.zenoh_flags, self.router, self.tls_dir)

    def identity_cfg(self, name: str) -> list[str]:
        """The --cfg KEY:VALUE items that give one process its own certificate (none without --tls-dir)."""
        if self.tls_dir is None:
            return []
        d = self.tls_dir.resolve()
        files = {"root_ca_certificate": d / "ca.pem", "listen_certificate": d / name / "cert.pem",
                 "listen_private_key": d / name / "key.pem", "connect_certificate": d / name / "cert.pem",
                 "connect_private_key": d / name / "key.pem"}
        return ['transport/link/protocols:["tls"]', "transport/link/tls/enable_mtls:true",
                *(f'transport/link/tls/{key}:"{path}"' for key, path in files.items())]

    def identity(self, name: str) -> list[str]:
        """identity_cfg as command-line flags for a child process."""
        return [f for item in self.identity_cfg(name) for f in ("--cfg", item)]

    def missing_identities(self, names: list[str]) -> list[str]:
        if self.tls_dir is None:
            return []
        need = [self.tls_dir / "ca.pem"] + [self.tls_dir / n / f for n in names for f in ("cert.pem", "key.pem")]
        return [str(p) for p in need if not p.is_file()]

    @property
    def client(self) -> bool:
        """The world and robots dial a router (theirs, or one per host) instead of meshing."""
        flags = list(self.zenoh_flags)
        return self.router or any(a == "--mode" and b == "client" for a, b in zip(flags, flags[1:], strict=False))

    def router_flags(self) -> list[str]:
        """zenoh_flags with --mode router: the router is a router, whatever mode its clients were given (a
        --mode, or a -c FILE that says `mode: "client"`, which the flag overrides)."""
        flags, keep, i = list(self.zenoh_flags), [], 0
        while i < len(flags):
            if flags[i] == "--mode":  # child_zenoh_flags gives it as a pair
                i += 2
                continue
            keep.append(flags[i])
            i += 1
        return [*keep, "--mode", "router"]

    def _client_flags(self) -> list[str]:
        mode = ["--mode", "client"] if self.router else []  # else --mode client is in zenoh_flags already
        return [*mode, *[f for e in self.connect for f in ("--connect", e)], *self.zenoh_flags]

    def world_flags(self, own_mesh: bool = False) -> list[str]:
        """The world's flags; with the robots' `own_mesh`, it dials none of them by gossip either (they dial it),
        so that a world and a robot are linked once."""
        if self.client:
            return self._client_flags()
        dials = ["--cfg", GOSSIP_WITHOUT_DIALS] if own_mesh else []
        return [*[f for e in self.world_listen for f in ("--listen", e)], *self.zenoh_flags, *dials]

    def robot_flags(self, mesh: tuple[int, ...] = (), index: int = 0) -> list[str]:
        """Robot `index`'s flags; in a mesh of its own (`mesh`, from own_mesh), it listens on its port, dials the
        robots before it, and dials no peer it learns of by gossip (it still gossips its own address: observers
        learn the robots from the world's gossip)."""
        if self.client:
            return self._client_flags()
        world = [f for e in self.connect for f in ("--connect", e)]
        if not mesh:
            return [*world, "--listen", self.robot_listen, *self.zenoh_flags]
        # the world once, on its first endpoint: on this host it listens on all of them, and a second link to it
        # is refused (Zenoh: one link a peer), so a robot would wait its --link-wait for it in vain
        world = world[:2]
        scheme = self.robot_listen.partition("/")[0]
        before = [f for port in mesh[:index] for f in ("--connect", f"{scheme}/127.0.0.1:{port}")]
        return [*world, *before, "--listen", f"{scheme}/127.0.0.1:{mesh[index]}", *self.zenoh_flags,
                "--cfg", GOSSIP_WITHOUT_DIALS]

    def own_mesh(self, robots: int) -> HeldPorts:
        """A port for each of a whole swarm's robots on this host, held till the caller closes them, when they
        mesh on loopback by the launcher's flags alone (no router, no --mode client, no config file, no --cfg of
        listen or connect endpoints), else none: their mesh is then made by gossip.

        By gossip, each robot dials every robot each of its peers tells it of: in a 100-robot mesh a late
        robot started some 8,600 such dials, peaked at about 100 MB, and in 4 of 9 runs a few of its links
        were never read on one side, so their genome queries went unanswered and the run forked from its
        seed's trace (docs/deploy.md, "A large mesh on one host"). Each robot dialling the ones before it, on
        ports given here, links every pair once, with no such dials; a robot still gossips, so that the world
        can tell observers where the robots listen. Robots of a swarm started in parts
        (hosts, or `--only robots` beside robots of another codebase) still find each other by gossip."""
        from swarm.zenoh_config import endpoint_parts

        scheme, host, port = endpoint_parts(self.robot_listen)
        flags = self.zenoh_flags
        items = [b for a, b in zip(flags, flags[1:], strict=False) if a == "--cfg"]
        chosen = {"-c", "--config", "--multicast-scouting"} & set(flags) or any(  # the user's own discovery
            item.startswith(("listen/", "connect/endpoints")) for item in items)
        if self.client or chosen or (host, port) != ("127.0.0.1", "0") or scheme not in ("tcp", "tls"):
            return HeldPorts()
        world = map(tcp_address, (*self.connect, *self.world_listen))
        return HeldPorts(robots, frozenset(address[1] for address in world if address is not None))


def accepts_tcp(endpoints: list[str] | tuple[str, ...], timeout: float = 1.0) -> bool | None:
    """Whether one of the tcp/ or tls/ `endpoints` accepts a connection (None: none of them is one)."""
    addresses = [a for a in map(tcp_address, endpoints) if a is not None]
    for host, port in addresses:
        try:
            socket.create_connection((host, port), timeout=timeout).close()
            return True
        except OSError:
            pass
    return False if addresses else None


def tcp_address(endpoint: str) -> tuple[str, int] | None:
    """('host', port) of a tcp/ or tls/ endpoint (`tcp/[::1]:7447#iface=lo` too), else None."""
    from swarm.zenoh_config import endpoint_parts

    scheme, host, port = endpoint_parts(endpoint)
    if scheme not in ("tcp", "tls") or not port.isdigit():
        return None
    return host, int(port)
