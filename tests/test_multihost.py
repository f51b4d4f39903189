"""A swarm split over three hosts (network namespaces, tests/netns.py): the world on h1, r00-r09 on
h2, r10-r19 on h3, all writing into one --out folder (the namespaces share the file system).

What is checked: the split run gives the same trace as `swarm sim`, in a peer mesh and with a router
per host; genome queries go straight from host to host (never through the world's host); and how long
the world takes to notice a host that goes silent, and to take its robots back when it returns.
Run with `pytest -s tests/test_multihost.py` to see the figures.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import netns
import pytest
from procs import read_json, ticks_done, wait_for

pytestmark = pytest.mark.slow

hosts = netns.fixture(3)

H2_IDS, H3_IDS = [f"r{i:02d}" for i in range(10)], [f"r{i:02d}" for i in range(10, 20)]
# 20 robots, 1500 lockstep ticks: about 25 s over three hosts on this 2-core machine (23-25 s measured),
# and enough meetings between robots of h2 and h3 (hundreds of answered queries each way)
SCENARIO = ["--scenario", "clean", "--robots", "20", "--steps", "1500", "--seed", "5", "--quiet"]
RUN_TIMEOUT = 240.0  # seconds for one split run: 10x the measured time, for a machine shared with other tests
START_TIMEOUT = 60.0  # seconds for one part to write its processes file: it takes well under a second
LEASE_MS = 2000  # the link lease for the host-loss test: a silent peer is dropped after 2 s
# the host-loss run: real time at 20 ticks/s for 1000 ticks (50 s), so the partition (from tick 100, 5 s in)
# and the rejoin after the heal both happen well inside the run
REALTIME = ["--scenario", "clean", "--robots", "20", "--steps", "1000", "--seed", "5", "--quiet", "--tick-hz", "20"]
PARTITION_SECONDS = 15.0  # the chaos issue's 15 s: 7 leases, so every link to h3 has expired well before the heal;
# and under the robots' 30 s --world-timeout, so h3's robots wait for the world to come back instead of exiting
NOTICE_SLACK = 1.5  # seconds past the lease for the world to notice a lost robot (measured: 2.02-2.03 s in all)
REJOIN_LIMIT = 15.0  # s after the heal for every robot to be back. Mostly 0.2-0.97 s; but a robot that has dialled
# the world for 15 s behind the cut dials every 2 s (its retry period doubled up to swarm.zenoh_config's 2 s), and a
# dial ends 8 s in: its next SYN can come 3 s after the heal (3.5 s in a CI run). That run's handshake then took 3.7 s
# more (7.29 s in all), and one of 2026-12-23 took 11.6 s; the failure's message now names both ends' dials
REDIAL_HEAL_AT = 7.3  # s into a dial begun behind a silent cut: just after the kernel's SYN at 7 s (0, 1, 2, 3, 4, 5,
# 7 s here; 0, 1, 3, 7 on kernels without tcp_syn_linear_timeouts), the worst moment for Zenoh's 10 s open
# timeout, which then heard nothing until its end
REDIAL_LIMIT = 2.0  # s after that heal for the link to be up: our 8 s open timeout (swarm.zenoh_config) ends the
# dial 0.7 s later and the next begins 0.2 s after that: about 0.9 s (measured 0.90-0.94 s; 2.87-2.94 with a 10 s one)
RELINK_LIMIT = 20.0  # seconds for the robots of h2 and h3 to link pair by pair, at the start and after the heal:
# a robot learns of the others by gossip once it is with the world (within REJOIN_LIMIT after a heal), then it
# takes a handshake a pair (measured: 1.2-4.0 s after the heal)


def swarm(*args: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *args]


@pytest.fixture(scope="module")
def sim_trace(tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("sim")
    r = subprocess.run(swarm("sim", *SCENARIO, "--out", str(out)), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads((out / "summary.json").read_text())["trace_sha256"]


def start_parts(net: netns.Network, out: Path, world: list[str], h2: list[str], h3: list[str],
                env: dict[str, str] | None = None) -> list[subprocess.Popen]:
    """The world's part on h1, then the robots' parts on h2 and h3, one after the other, each once the
    part before it has written its processes file (each part writes its own run_config*.json)."""
    procs = []
    for host, flags, part in (("h1", world, "world"), ("h2", h2, "robots-r00-r09"), ("h3", h3, "robots-r10-r19")):
        procs.append(net.spawn(host, swarm("run", *flags, "--out", str(out)), out.parent / f"{part}.log", env=env))
        wait_for(lambda part=part: (out / f"processes-{part}.json").exists(), START_TIMEOUT, f"the {part} part")
    return procs


def finish(procs: list[subprocess.Popen], out: Path, timeout: float = RUN_TIMEOUT) -> dict:
    world, *robots = procs
    code = world.wait(timeout)
    assert code == 0, (out.parent / "world.log").read_text()[-3000:]
    for p in robots:
        assert p.wait(60) == 0, "a robots' part failed"
    return json.loads((out / "summary.json").read_text())


def cross_answers(summary: dict) -> tuple[int, int]:
    """Genome queries answered across hosts: (h2's robots answered by h3's, h3's answered by h2's)."""
    answered = summary["genome_peers_answered"]
    h2_from_h3 = sum(n for rid in H2_IDS for peer, n in answered[rid].items() if peer in H3_IDS)
    h3_from_h2 = sum(n for rid in H3_IDS for peer, n in answered[rid].items() if peer in H2_IDS)
    return h2_from_h3, h3_from_h2


def genome_bytes(out: Path) -> int:
    """Bytes of one genome on the wire (float64 genes): the least an answer to a genome query weighs."""
    first = json.loads((out / "robots" / "r00" / "status.jsonl").read_text().splitlines()[0])
    return 8 * len(first["genome"])


def peers_on(net: netns.Network, host: str, other: str) -> list[tuple[str, str]]:
    """Established TCP connections inside `host` whose far end is on `other`."""
    addr = net[other].addr + ":"
    return [(local, peer) for local, peer in net.tcp_established(host) if peer.startswith(addr)]


def robot_pairs(net: netns.Network) -> set[tuple[int, int]]:
    """Distinct pairs of processes, one on h2 and one on h3, that an established TCP connection links:
    `ss -p` on each side names the process of its end, so a pair with two links counts once."""
    def ends(host: str, other: str) -> dict[tuple[str, str], int]:
        out = net.run(host, ["ss", "-tnpH", "state", "established"], timeout=10).stdout
        found = {}
        for line in out.splitlines():
            cols, pid = line.split(), re.search(r"pid=(\d+)", line)
            if len(cols) >= 5 and pid and cols[3].startswith(net[other].addr + ":"):
                found[(cols[2], cols[3])] = int(pid.group(1))
        return found

    h2, h3 = ends("h2", "h3"), ends("h3", "h2")
    return {(pid, h3[(peer, local)]) for (local, peer), pid in h2.items() if (peer, local) in h3}


def watch_connections(net: netns.Network, world: subprocess.Popen) -> dict[str, int]:
    """Poll `ss` in every host while the world runs; the most connections seen between each pair of hosts."""
    most = {"h1-h2": 0, "h1-h3": 0, "h2-h3": 0}
    while world.poll() is None:
        for pair in most:
            a, b = pair.split("-")
            most[pair] = max(most[pair], len(peers_on(net, a, b)))
        time.sleep(1.0)  # a second between samples: ss in three namespaces costs about 50 ms of CPU
    return most


def test_three_hosts_peer_mesh_equals_sim_and_genomes_go_host_to_host(hosts: netns.Network, sim_trace: str,
                                                                      tmp_path: Path) -> None:
    net, out = hosts, tmp_path / "run"
    counting = net.count_traffic()
    t0 = time.monotonic()
    procs = start_parts(
        net, out,
        world=["--only", "world", *SCENARIO, "-l", net["h1"].endpoint(7447)],
        h2=["--only", "robots", "--ids", "r00-r09", *SCENARIO, "-e", net["h1"].endpoint(7447),
            "--robot-listen", net["h2"].endpoint(0)],
        h3=["--only", "robots", "--ids", "r10-r19", *SCENARIO, "-e", net["h1"].endpoint(7447),
            "--robot-listen", net["h3"].endpoint(0)])
    most = watch_connections(net, procs[0])
    s = finish(procs, out)
    seconds = time.monotonic() - t0
    h2_from_h3, h3_from_h2 = cross_answers(s)
    traffic = net.traffic() if counting else {}
    answer_bytes = genome_bytes(out)
    figures = (f"peer mesh over 3 hosts: {seconds:.1f} s, {s['ticks_run']} ticks, {s['steps_per_second']:.0f} "
               f"steps/s; queries failed {s['genome_queries_failed']} of {sum(s['genome_queries_made'].values())}; "
               f"trace {s['trace_sha256'][:12]} (sim {sim_trace[:12]}); answers h2<-h3 {h2_from_h3}, "
               f"h3<-h2 {h3_from_h2}; most TCP connections seen {most}; bytes sent host to host {traffic}; "
               f"one genome {answer_bytes} B")
    print("\nmultihost:", figures)
    assert s["ticks_run"] == 1500 and s["robots_reporting"] == 20, figures
    assert s["trace_sha256"] == sim_trace, figures
    # a query can go unanswered across hosts (seen once: 2 of 1186, cause not found, in a run whose trace still
    # matched: the skipped meetings changed nothing); a missing link between two robots would cost far more
    assert s["genome_queries_failed"] <= 0.01 * sum(s["genome_queries_made"].values()), figures
    assert h2_from_h3 > 0 and h3_from_h2 > 0, figures
    # host-level evidence: robots of h2 and h3 hold TCP connections to each other, not only to h1
    assert most["h2-h3"] > 0, figures
    if counting:  # and the answers' bytes went straight from one robot host to the other
        assert traffic["h3"]["h2"] >= h2_from_h3 * answer_bytes, figures
        assert traffic["h2"]["h3"] >= h3_from_h2 * answer_bytes, figures


def test_a_router_per_host_with_clients_equals_sim(hosts: netns.Network, sim_trace: str, tmp_path: Path) -> None:
    net, out = hosts, tmp_path / "run"
    counting = net.count_traffic()
    for h in net.hosts:  # router hN listens on its address and on loopback, and links to the routers before it
        uplinks = [f for other in net.hosts if other.index < h.index for f in ("-e", other.endpoint(7447))]
        net.spawn(h, swarm("router", "-l", h.endpoint(7447), "-l", "tcp/127.0.0.1:7447", *uplinks),
                  tmp_path / f"router-{h.name}.log")
    for h in net.hosts:
        wait_for(lambda h=h: '"router"' in (tmp_path / f"router-{h.name}.log").read_text(), START_TIMEOUT,
                 f"the router on {h.name}")
    wait_for(lambda: all(len(peers_on(net, "h3", o)) for o in ("h1", "h2")), START_TIMEOUT, "the router mesh")
    # every process is a client of its own host's router; the world's part names it with --cfg only
    # (which every child of `swarm run` gets), not -e: a client's endpoint may come from the config
    local = ["--mode", "client", "--cfg", 'connect/endpoints:["tcp/127.0.0.1:7447"]']
    t0 = time.monotonic()
    procs = start_parts(net, out, world=["--only", "world", *SCENARIO, *local],
                        h2=["--only", "robots", "--ids", "r00-r09", *SCENARIO, *local, "-e", "tcp/127.0.0.1:7447"],
                        h3=["--only", "robots", "--ids", "r10-r19", *SCENARIO, *local, "-e", "tcp/127.0.0.1:7447"])
    most = watch_connections(net, procs[0])
    s = finish(procs, out)
    seconds = time.monotonic() - t0
    h2_from_h3, h3_from_h2 = cross_answers(s)
    traffic = net.traffic() if counting else {}
    figures = (f"router per host, clients: {seconds:.1f} s, {s['steps_per_second']:.0f} steps/s; queries failed "
               f"{s['genome_queries_failed']} of {sum(s['genome_queries_made'].values())}; trace "
               f"{s['trace_sha256'][:12]} (sim {sim_trace[:12]}); answers h2<-h3 {h2_from_h3}, h3<-h2 "
               f"{h3_from_h2}; most TCP connections seen {most}; bytes sent host to host {traffic}")
    print("\nmultihost:", figures)
    assert s["ticks_run"] == 1500 and s["robots_reporting"] == 20, figures
    assert s["trace_sha256"] == sim_trace, figures
    assert s["genome_queries_failed"] <= 0.01 * sum(s["genome_queries_made"].values()), figures
    assert h2_from_h3 > 0 and h3_from_h2 > 0, figures
    # only the routers link hosts: one connection for each pair (two would be a router's passing duplicate);
    # robots linking across hosts would make ten or more
    assert all(1 <= n <= 2 for n in most.values()), figures
    if counting:  # h2 and h3 swap genomes over their own routers' link, not through h1
        assert traffic["h3"]["h2"] >= h2_from_h3 * genome_bytes(out), figures


def membership(out: Path) -> list[dict]:
    """The world's own log of robots joining and leaving (out/membership.jsonl), with wall-clock times."""
    path = out / "membership.jsonl"
    rows = []
    for line in (path.read_text().splitlines() if path.exists() else []):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line being written
    return rows


# Zenoh's own log of dials and links, in each process's log under out/logs/: a rejoin that takes too long says why
DIAL_LOG = {**os.environ, "RUST_LOG": "zenoh::net::runtime::orchestrator=debug,zenoh_transport::unicast=debug"}
DIAL_LINE = re.compile(r"(?i)deadline|timed out|os error|unable to|failed")  # besides the lines naming the world's
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def dial_lines(out: Path, robot: str, world: str, since: float, until: float, most: int = 12) -> list[str]:
    """What a robot's log (with DIAL_LOG) says from `since` to `until` (epoch s) of its dials to the world
    (`world`: its address) and of failures, for a failure's message."""
    try:
        lines = (out / "logs" / f"{robot}.log").read_text(errors="replace").splitlines()
    except OSError:
        return []
    found = []
    for line in (ANSI.sub("", raw) for raw in lines):
        try:
            at = datetime.fromisoformat(line.split(" ", 1)[0].replace("Z", "+00:00")).timestamp()
        except ValueError:
            continue  # not a line of Zenoh's log
        if since <= at <= until and (world in line or DIAL_LINE.search(line)):
            found.append(line[:200])
    return found[-most:]


def everyone_back_at(rows: list[dict], since: float, ids: list[str]) -> float | None:
    """The first time at or after `since` when the world held every robot in `ids` again."""
    present: set[str] = set()
    for row in rows:
        (present.add if row["joined"] else present.discard)(row["robot"])
        if row["t"] >= since and present >= set(ids):
            return row["t"]
    return None


def test_a_silent_host_loss_is_noticed_after_the_lease_and_its_robots_rejoin(hosts: netns.Network,
                                                                             tmp_path: Path) -> None:
    net, out = hosts, tmp_path / "run"
    lease = ["--lease-ms", str(LEASE_MS)]
    procs = start_parts(
        net, out,
        world=["--only", "world", *REALTIME, *lease, "-l", net["h1"].endpoint(7447)],
        h2=["--only", "robots", "--ids", "r00-r09", *REALTIME, *lease, "-e", net["h1"].endpoint(7447),
            "--robot-listen", net["h2"].endpoint(0)],
        h3=["--only", "robots", "--ids", "r10-r19", *REALTIME, *lease, "-e", net["h1"].endpoint(7447),
            "--robot-listen", net["h3"].endpoint(0)], env=DIAL_LOG)
    wait_for(lambda: ticks_done(out) >= 100, RUN_TIMEOUT, "100 real-time ticks")
    pairs, tick_100 = len(H2_IDS) * len(H3_IDS), time.time()  # every robot of h2 links to every robot of h3
    linked = wait_for(lambda: len(robot_pairs(net)) >= pairs and time.time(), RELINK_LIMIT, "the mesh", step=0.5)
    cut = time.time()
    method = net.partition("h3", side="network")  # past h3's stack: its TCP backs off, as behind a cut cable
    time.sleep(PARTITION_SECONDS)
    pairs_cut = len(robot_pairs(net))  # the links across the cut, dropped at their lease
    healed = time.time()
    net.heal("h3")
    try:
        back = wait_for(lambda: everyone_back_at(membership(out), healed, H2_IDS + H3_IDS), REJOIN_LIMIT + 30,
                        "every robot back in the world", step=0.2)
    except AssertionError as exc:
        dials = dial_lines(out, H3_IDS[0], net["h1"].addr, cut, time.time())
        raise AssertionError(f"{exc}; what {H3_IDS[0]}'s log says of its dials since the cut: {dials}") from None
    # and every pair of robots across the cut linked again: each pair has one dialler (the greater Zenoh id,
    # swarm.zenoh_config.AUTOCONNECT_STRATEGY), which dials when gossip tells it of the other
    relinked = wait_for(lambda: len(robot_pairs(net)) >= pairs and time.time(), RELINK_LIMIT,
                        f"the {pairs} robot pairs of h2 and h3 linked again", step=0.5)
    s = finish(procs, out)
    rows = membership(out)
    first_leave = {r["robot"]: r["t"] - cut for r in reversed(rows) if not r["joined"] and cut <= r["t"] <= back}
    during = healed - cut
    h3_left = sorted(first_leave[rid] for rid in H3_IDS if first_leave.get(rid, 1e9) <= during)
    h3_late = sorted(first_leave[rid] for rid in H3_IDS if first_leave.get(rid, -1) > during)
    collateral = sorted(rid for rid in first_leave if rid in H2_IDS)
    flaps = sum(1 for r in rows if healed <= r["t"] <= back)
    joins = {r["robot"]: round(r["t"] - healed, 2) for r in rows if r["joined"] and healed <= r["t"] <= back}
    figures = (f"partition of h3 by {method}, lease {LEASE_MS} ms, for {PARTITION_SECONDS:.0f} s: the world noticed "
               f"{len(h3_left)} of h3's 10 robots during the partition, after {[round(x, 2) for x in h3_left]} s, "
               f"{len(h3_late)} only after the heal, at {[round(x, 2) for x in h3_late]} s; h2 robots it dropped "
               f"(and took back): {collateral}; every robot back {back - healed:.2f} s after the heal, after "
               f"{flaps} joins and leaves (the last join of each, s after the heal: {joins}); all {pairs} robot "
               f"pairs of h2 and h3 linked {linked - tick_100:.1f} s "
               f"after tick 100, {pairs_cut} at the partition's end, all again {relinked - healed:.1f} s after the "
               f"heal; world counters {s['world_counters']}; acts missing "
               f"{s['missing_fraction']:.1%}")
    print("\nmultihost:", figures)
    assert h3_left and h3_left[0] <= LEASE_MS / 1000 + NOTICE_SLACK, figures
    slowest = max(joins, key=joins.get, default=H3_IDS[0])
    dials = dial_lines(out, slowest, net["h1"].addr, healed - 10, back, most=30)  # from the dial the heal found
    accepts = dial_lines(out, "world", net["h3"].addr, healed - 1, back, most=30)
    assert back - healed <= REJOIN_LIMIT, (f"{figures}; what {slowest}'s log says of its dials from 10 s before the "
                                           f"heal: {dials}; what the world's says of h3's links since: {accepts}")
    assert pairs_cut < pairs, figures  # the cut did cut them: their coming back is news
    assert s["ticks_run"] == 1000 and s["robots_reporting"] == 20, figures
    assert all(code == 0 for code in read_json(out / "robots-r10-r19.json")["robot_exit_codes"].values()), figures
    # every robot of h3 noticed at the lease, and the others kept working: no robot of h2 dropped. Before the
    # receive pool (swarm.zenoh_config.RX_WORKERS), Zenoh's 10 s SO_LINGER close of each dead link blocked
    # the one runtime worker: the world noticed 1 or 2 of h3's robots and dropped h2's too (docs/deploy.md)
    assert len(h3_left) == 10 and h3_left[-1] <= LEASE_MS / 1000 + NOTICE_SLACK, figures
    assert not collateral, figures


def test_a_dial_begun_behind_a_silent_cut_is_through_soon_after_the_heal(hosts: netns.Network, tmp_path: Path) -> None:
    """A robot that loses its world behind a cut (its host's stack sees no error) dials again and again;
    the heal must not find it stuck in a dial whose SYNs the kernel has stopped resending for now."""
    if not netns.have_nft():  # partition would set the link down: the dial would fail at once, not hang
        pytest.skip("a network-side cut needs nft: apt-get install nftables")
    net = hosts
    peer = [sys.executable, str(Path(__file__).resolve().parent / "sec_peer.py"), "--seconds", "60"]
    listener_log, dialler_log = tmp_path / "listener.log", tmp_path / "dialler.log"
    seen_at = lambda log, what: (what in log.read_text() if log.exists() else False) and time.time()  # noqa: E731
    procs = [net.spawn("h1", [*peer, "-l", net["h1"].endpoint(7450)], listener_log)]
    try:
        wait_for(lambda: seen_at(listener_log, '"ready"'), START_TIMEOUT, "the listener's session")
        net.partition("h2", side="network")
        procs.append(net.spawn("h2", [*peer, "-e", net["h1"].endpoint(7450), "-l", net["h2"].endpoint(0)], dialler_log))
        opened = wait_for(lambda: seen_at(dialler_log, '"opening"'), START_TIMEOUT, "the dialler's first dial")
        time.sleep(max(0.0, opened + REDIAL_HEAL_AT - time.time()))
        assert '"n": 1' not in dialler_log.read_text(), "the cut did not cut: the dialler linked behind it"
        healed = time.time()
        net.heal("h2")
        linked = wait_for(lambda: seen_at(dialler_log, '"n": 1'), 30, "the dialler's link to the listener", step=0.02)
        figures = (f"a dial from behind a network-side cut, healed {healed - opened:.2f} s after it began: linked "
                   f"{linked - healed:.2f} s after the heal")
        print("\nredial:", figures)
        assert linked - healed <= REDIAL_LIMIT, figures
    finally:
        net.heal("h2")
        for proc in procs:
            netns.kill_group(proc)
