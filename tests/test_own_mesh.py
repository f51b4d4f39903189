"""A whole swarm on one host meshes by the launcher's flags, not by gossip: each robot listens on a port of
its own and dials the robots before it, so every pair is linked once (swarm.endpoints.Network.own_mesh)."""

import argparse
import json
import os
import signal
import socket
import subprocess
from pathlib import Path

import pytest
import zenoh
from procs import read_json, running, ticks_done, wait_for

from swarm.endpoints import GOSSIP_WITHOUT_DIALS, HeldPorts, LaunchError, Network, free_port, free_ports
from swarm.zenoh_config import add_zenoh_arguments, config_from_args

STARTED = 60  # s until a process of the run is (re)started: interpreters importing numpy and zenoh on 2 cores
TICKING = 120  # s until 50 ticks are done: 7 processes starting on 2 cores (~5 s idle)
LINKED = 20  # s until the links are up: a dial retried every 2 s at most, and a 10 s lease for the dead one's


def dialled(flags: list[str]) -> list[str]:
    return [flags[i + 1] for i, f in enumerate(flags) if f == "--connect"]


def test_each_robot_listens_on_its_own_port_and_dials_the_robots_before_it() -> None:
    net = Network(world_listen=("tcp/127.0.0.1:7447",)).resolved()
    held = net.own_mesh(5)
    held.close()
    mesh = held.ports
    assert len(set(mesh)) == 5 and 7447 not in mesh
    links = set()
    for index, port in enumerate(mesh):
        flags = net.robot_flags(mesh, index)
        assert flags[flags.index("--listen") + 1] == f"tcp/127.0.0.1:{port}"
        assert dialled(flags) == ["tcp/127.0.0.1:7447", *(f"tcp/127.0.0.1:{p}" for p in mesh[:index])]
        assert flags[-2:] == ["--cfg", GOSSIP_WITHOUT_DIALS]  # after the user's --cfg: it wins
        links |= {frozenset((port, int(e.rpartition(":")[2]))) for e in dialled(flags)[1:]}
    assert len(links) == 5 * 4 // 2  # every pair once
    assert net.world_flags(True)[-2:] == ["--cfg", GOSSIP_WITHOUT_DIALS]  # the robots dial the world: once a pair
    assert GOSSIP_WITHOUT_DIALS not in net.world_flags()


def test_the_flags_give_a_robot_a_session_that_dials_no_peer_by_gossip() -> None:
    net = Network(world_listen=("tcp/127.0.0.1:7447",)).resolved()
    held = net.own_mesh(3)
    held.close()
    mesh = held.ports
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, listen_default=["tcp/127.0.0.1:0"])
    conf = config_from_args(p.parse_args(net.robot_flags(mesh, 2)))
    assert json.loads(conf.get_json("scouting/gossip/autoconnect")) == {"peer": [], "router": []}
    assert json.loads(conf.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{mesh[2]}"]
    assert len(json.loads(conf.get_json("connect/endpoints"))) == 3  # the world and the two robots before it


@pytest.mark.parametrize("net", [
    Network(router=True), Network(zenoh_flags=("--mode", "client")), Network(zenoh_flags=("--config", "z.json5")),
    Network(zenoh_flags=("--multicast-scouting",)), Network(robot_listen="tcp/10.0.0.5:0"),
    Network(robot_listen="tcp/127.0.0.1:7500"),
    Network(zenoh_flags=("--cfg", 'listen/endpoints:["tcp/127.0.0.1:7600"]')),
    Network(zenoh_flags=("--cfg", 'connect/endpoints:["tcp/127.0.0.1:7601"]'))])
def test_robots_the_user_networks_find_each_other_by_gossip_as_before(net: Network) -> None:
    net = net.resolved()
    assert net.own_mesh(4).ports == ()
    flags = net.robot_flags(net.own_mesh(4).ports, 0)
    assert GOSSIP_WITHOUT_DIALS not in flags


def test_free_ports_are_distinct_and_leave_out_the_ones_taken() -> None:
    first = free_ports(200)
    assert len(set(first)) == 200
    again = free_ports(50, frozenset(first))
    assert len(set(again)) == 50 and not set(again) & set(first)


def test_held_ports_keep_other_launchers_off_and_let_a_robot_listen(tmp_path: Path) -> None:
    """Another launcher's draw binds plainly, and fails on a port held here; a Zenoh session still listens on
    it (its listener asks for reuse, and the held socket never listens), and takes a connection there."""
    held = HeldPorts(2)
    port = held.ports[0]
    with socket.socket() as other, pytest.raises(OSError):
        other.bind(("127.0.0.1", port))
    assert not set(held.ports) & set(free_ports(300))
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    session = zenoh.open(config_from_args(p.parse_args(["-l", f"tcp/127.0.0.1:{port}"])))
    try:
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    finally:
        session.close()
        held.close()
    with socket.socket() as again:
        again.bind(("127.0.0.1", port))  # free once closed


def established(pid: int) -> int:
    """How many established TCP connections process `pid` holds (`ss -p` names the process of each end)."""
    out = subprocess.run(["ss", "-tnpH", "state", "established"], capture_output=True, text=True, timeout=10).stdout
    return sum(f"pid={pid}," in line for line in out.splitlines())


@pytest.mark.slow
def test_a_robot_killed_in_a_mesh_of_its_own_is_linked_with_every_peer_again(tmp_path: Path) -> None:
    """Every robot of a 6-robot run holds one link to the world and one to each other robot (and the world one to
    each robot: neither dials a peer by gossip, which linked a world and a robot twice); a robot SIGKILLed
    and restarted dials the robots before it again, and those after it dial it again (a configured endpoint is
    retried, every 2 s at most), so it is linked with all of them again, as they are with it."""
    out = tmp_path / "run"
    with running("run", "--robots", "6", "--steps", "100000", "--out", str(out), "--quiet", log=tmp_path / "run.log"):
        wait_for(lambda: ticks_done(out) >= 50, TICKING, "50 ticks")
        pids = read_json(out / "processes.json")["pids"]
        robots = [pids["world"], *(pids[f"r{i:02d}"] for i in range(6))]
        wait_for(lambda: all(established(p) == 6 for p in robots), LINKED, "every robot linked with 6 others")
        # at the mesh's start a robot waits long for its links (the ones before it are starting too), restarted
        # only its default second (a peer it dials may be paused or gone)
        assert link_wait(pids["r03"]) == "60.0"
        os.kill(pids["r03"], signal.SIGKILL)
        again = wait_for(lambda: (p := read_json(out / "processes.json")["pids"]["r03"]) != pids["r03"] and p,
                         STARTED, "r03 restarted")
        assert link_wait(again) is None
        robots[4] = again
        wait_for(lambda: all(established(p) == 6 for p in robots), LINKED, "every robot linked again with 6 others")


def link_wait(pid: int) -> str | None:
    """The --link-wait a process was started with, from its command line (waited for: a process just
    restarted reads empty until its exec has set its arguments, which would pass for 'none')."""
    cmdline = Path(f"/proc/{pid}/cmdline")
    argv = wait_for(lambda: (raw := cmdline.read_bytes()) and raw.decode().split("\0"), STARTED, f"{pid}'s arguments")
    return argv[argv.index("--link-wait") + 1] if "--link-wait" in argv else None


def test_no_free_ports_for_the_robots_is_one_line_that_says_how_to_do_without(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object) -> None:
        raise OSError("in use")

    monkeypatch.setattr(socket.socket, "bind", refuse)
    with pytest.raises(LaunchError, match=r"no 5 free TCP ports .* --robot-listen tcp/localhost:0"):
        HeldPorts(5)
    with pytest.raises(LaunchError, match="for the world; give it one with -l"):
        free_port()


def test_the_robots_ports_leave_out_every_port_of_the_world(monkeypatch: pytest.MonkeyPatch) -> None:
    """The world's listen port and the one robots dial (another, behind a forwarding, say) are both the world's."""
    listen, dialled = free_ports(2)
    draws = iter([listen, dialled, listen, *free_ports(3, frozenset((listen, dialled)))])

    class Scripted:
        def randrange(self, low: int, high: int) -> int:
            return next(draws)

    monkeypatch.setattr("swarm.endpoints.random.SystemRandom", Scripted)
    net = Network(world_listen=(f"tcp/127.0.0.1:{listen}",), connect=(f"tcp/127.0.0.1:{dialled}",)).resolved()
    with net.own_mesh(3) as held:
        assert len(held.ports) == 3 and not {listen, dialled} & set(held.ports)


def test_a_world_port_held_by_the_caller_is_the_one_the_world_listens_on() -> None:
    with HeldPorts(1) as held:
        net = Network().resolved(held.ports[0])
        assert net.world_listen == (f"tcp/127.0.0.1:{held.ports[0]}",) and net.connect == net.world_listen


def test_too_many_open_files_to_draw_ports_is_one_line_that_names_the_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_more(*args: object, **kwargs: object) -> None:
        raise OSError(24, "Too many open files")

    monkeypatch.setattr("swarm.endpoints.socket.socket", no_more)
    with pytest.raises(LaunchError, match=r"Too many open files.*ulimit -n"):
        HeldPorts(40)


def test_a_robot_of_the_mesh_dials_a_world_of_several_endpoints_once() -> None:
    """A second link to the same world is refused (one link a peer), and a robot waits for every endpoint it
    dials: with `-l A -l B` every robot of the mesh waited its 60 s at the start for B."""
    net = Network(world_listen=("tcp/127.0.0.1:7447", "tcp/[::1]:7448")).resolved()
    held = net.own_mesh(3)
    held.close()
    assert dialled(net.robot_flags(held.ports, 2)) == ["tcp/127.0.0.1:7447",
                                                        *(f"tcp/127.0.0.1:{p}" for p in held.ports[:2])]
    assert dialled(net.robot_flags()) == ["tcp/127.0.0.1:7447", "tcp/[::1]:7448"]  # by gossip: as given
