"""The secured network of deploy/, over real Zenoh sessions in real processes on loopback.

Each process is tests/sec_peer.py (the same zenoh flags as `swarm world` and `swarm robot`) or the
real `swarm` command, with a config from deploy/ and a certificate from deploy/make-test-ca.sh.
Every "nothing arrives" below has a positive control in the same test, through the same
processes, so a dead network cannot pass for a secure one; the access-control tests also run
without the policy, where the forged messages must arrive, so it is the policy that stops them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from procs import free_port
from sec_nodes import Node, linked, matching, ready, reply, sample

from swarm import wire

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
SEC_PEER = Path(__file__).resolve().parent / "sec_peer.py"
SWARM = "sec"  # not "default": the policy generator must follow --swarm
KEYS = wire.Keys(SWARM)
ROBOTS = 3  # r00 sends and listens, r01 forges, r02 is spare; the policy covers exactly these

# Timing. Links over loopback come up in about 0.2 s and a sample crosses in well under 10 ms on an
# idle machine (measured while writing this file); the limits below are for 2 busy shared cores.
START_S = 20.0  # a child's Python start, zenoh import and session open
# (the positive control's limit, DELIVERY_S, is in sec_nodes: a Node's wait takes it)
PERIOD_S = 0.05  # between a child's puts/gets: 20 a second, so a leak has many chances in the window below
AFTER = 10  # after a forger's messages are routed to the victim, the victim must get this many genuine
#            messages (10 periods, 0.5 s) before we conclude that none of the forged ones got through
REFUSED_S = 2.0  # an intruder that has no link after this long (ten times a genuine link's set-up) has none


@pytest.fixture
def spawn() -> Iterator[Callable[..., Node]]:
    """Start children; every one is killed with its process group when the test ends, pass or fail."""
    nodes: list[Node] = []

    def start(name: str, *args: str, command: list[str] | None = None) -> Node:
        argv = command or [sys.executable, str(SEC_PEER), "--stdin", "--label", name, "--period", str(PERIOD_S)]
        node = Node(name, [*argv, *args])
        nodes.append(node)
        return node

    yield start
    for node in nodes:
        node.stop()


# ----------------------------------------------------------------------------- certificates and configs
@pytest.fixture(scope="module")
def ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("tls")
    subprocess.run(["bash", str(DEPLOY / "make-test-ca.sh"), str(folder), str(ROBOTS)], check=True,
                   capture_output=True, timeout=60)
    return folder


def tls(ca: Path, name: str | None) -> list[str]:
    """--cfg flags for one identity (the same five lines as the systemd units); None: the CA only."""
    flags = ["--cfg", f'transport/link/tls/root_ca_certificate:"{ca / "ca.pem"}"']
    if name is not None:
        for side in ("listen", "connect"):
            flags += ["--cfg", f'transport/link/tls/{side}_certificate:"{ca / name / "cert.pem"}"',
                      "--cfg", f'transport/link/tls/{side}_private_key:"{ca / name / "key.pem"}"']
    return flags


def make_acl(out: Path, *args: str) -> Path:
    """Run the generator as an operator would; its output is the config the processes load."""
    r = subprocess.run([sys.executable, str(DEPLOY / "make_acl.py"), *args], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    out.write_text(r.stdout)
    return out


@pytest.fixture(scope="module")
def mesh_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("acl") / "mesh.json5"
    return make_acl(out, "--robots", str(ROBOTS), "--swarm", SWARM, "--base", "deploy/peer-mtls.json5")


@pytest.fixture(params=["policy", "no policy"])
def mesh_config(request: pytest.FixtureRequest, mesh_policy: Path) -> tuple[Path, bool]:
    """The generated policy, or, as the control, the same mesh without it."""
    return (mesh_policy, True) if request.param == "policy" else (DEPLOY / "peer-mtls.json5", False)


def world_and(spawn: Callable[..., Node], config: Path, ca: Path, world_args: list[str]) -> tuple[Node, list[str]]:
    """The world, listening on a fresh port, and the flags that make another peer dial it."""
    port = free_port()
    world = spawn("world", "-c", str(config), "-l", f"tls/127.0.0.1:{port}", *tls(ca, "world"), *world_args)
    world.wait(ready, "session", START_S)
    return world, ["-c", str(config), "-l", "tls/127.0.0.1:0", "-e", f"tls/localhost:{port}"]


# ----------------------------------------------------------------------------- the test CA
def test_test_ca_signs_every_identity_and_a_second_run_changes_nothing(ca: Path) -> None:
    names = ["world", "router", "watch", *(wire.robot_id(i, ROBOTS) for i in range(ROBOTS))]

    def verify(cert: Path, root: str) -> bool:
        return subprocess.run(["openssl", "verify", "-CAfile", str(ca / root), str(cert)],
                              capture_output=True).returncode == 0

    def subject(cert: Path) -> str:
        return subprocess.run(["openssl", "x509", "-in", str(cert), "-noout", "-subject"], capture_output=True,
                              text=True, check=True).stdout

    for name in names:
        assert verify(ca / name / "cert.pem", "ca.pem"), name
        assert f"CN = {name}" in subject(ca / name / "cert.pem")
    intruder = ca / "intruder" / "cert.pem"
    assert "CN = world" in subject(intruder)  # a forged name...
    assert verify(intruder, "rogue-ca.pem") and not verify(intruder, "ca.pem")  # ...from the wrong CA
    before = {p: p.read_bytes() for p in ca.rglob("*.pem")}
    subprocess.run(["bash", str(DEPLOY / "make-test-ca.sh"), str(ca), str(ROBOTS)], check=True, capture_output=True,
                   timeout=60)
    assert {p: p.read_bytes() for p in ca.rglob("*.pem")} == before


# ----------------------------------------------------------------------------- mutual TLS
@pytest.mark.parametrize("intruder", ["rogue-ca", "no-certificate"])
def test_mtls_mesh_shuts_out_a_certificate_from_another_ca_or_none(spawn: Callable[..., Node], ca: Path,
                                                                   intruder: str) -> None:
    """The intruder trusts our CA (so it could check the world) but cannot prove itself: no link, no data."""
    sense = KEYS.sense("r00")
    world, dial = world_and(spawn, DEPLOY / "peer-mtls.json5", ca, ["--put", sense, "--sub", KEYS.root + "/**"])
    r00 = spawn("r00", *dial, *tls(ca, "r00"), "--sub", sense)
    own = tls(ca, None)
    if intruder == "rogue-ca":
        own += tls(ca, "intruder")[2:]  # its own (rogue) certificate and key, on both sides
    else:  # plain TLS: it checks the world and shows nothing; without a key it cannot listen, so it only dials
        own += ["--cfg", "transport/link/tls/enable_mtls:false", "--cfg", "listen/endpoints:[]"]
    bad = spawn("intruder", *dial, *own, "--sub", KEYS.root + "/**", "--put", sense)
    bad.wait(ready, "session", START_S)
    r00.wait(sample(sense, "world"), "sample from the world")  # the mesh works meanwhile
    time.sleep(max(0.0, REFUSED_S - (time.monotonic() - bad.started)))
    c0 = r00.count(sample(sense, "world"))
    r00.wait(sample(sense, "world"), "more samples from the world", n=c0 + AFTER)
    assert bad.count(linked) == 0, bad.events
    assert bad.count(sample(sense, "world")) == 0  # (it does hear its own puts: local delivery)
    assert r00.count(sample(sense, "intruder")) == 0
    assert world.count(lambda e: e["ev"] == "sample" and e["payload"].startswith("intruder")) == 0


@pytest.mark.parametrize("identity,opens", [("r01", True), ("intruder", False), (None, False)],
                         ids=["swarm-certificate", "rogue-ca", "no-certificate"])
def test_mtls_client_without_a_swarm_certificate_gets_no_session(spawn: Callable[..., Node], ca: Path,
                                                                  identity: str | None, opens: bool) -> None:
    """deploy/client.json5 against a listener of the swarm: the session opens only with our CA's certificate."""
    port = free_port()
    world = spawn("world", "-c", str(DEPLOY / "peer-mtls.json5"), "-l", f"tls/127.0.0.1:{port}", *tls(ca, "world"))
    world.wait(ready, "session", START_S)
    flags = tls(ca, "r01") if identity == "r01" else tls(ca, None)
    if identity == "intruder":
        flags += tls(ca, "intruder")[2:]
    elif identity is None:
        flags += ["--cfg", "transport/link/tls/enable_mtls:false"]
    client = spawn("client", "-c", str(DEPLOY / "client.json5"), "-e", f"tls/localhost:{port}", *flags)
    first = client.wait(lambda e: e["ev"] in ("ready", "error"), "session or error", START_S)[0]
    assert first["ev"] == ("ready" if opens else "error"), first
    if opens:
        client.wait(linked, "link to the world")


# ----------------------------------------------------------------------------- access control (mTLS mesh)
def test_only_the_world_may_send_sense_frames(spawn: Callable[..., Node], ca: Path,
                                              mesh_config: tuple[Path, bool]) -> None:
    """r01 puts on r00's sense key; r00's subscriber must get the world's frames and none of r01's."""
    config, with_policy = mesh_config
    sense = KEYS.sense("r00")
    world, dial = world_and(spawn, config, ca, ["--put", sense])
    r00 = spawn("r00", *dial, *tls(ca, "r00"), "--sub", sense)
    r01 = spawn("r01", *dial, *tls(ca, "r01"), "--put", sense)
    r00.wait(sample(sense, "world"), "sense frame from the world")  # the positive control
    r01.wait(matching(sense), "a route from r01 to r00's subscriber")  # r01's puts do go out to r00
    c0 = r00.count(sample(sense, "world"))
    r00.wait(sample(sense, "world"), "more frames from the world", n=c0 + AFTER)
    forged = r00.count(sample(sense, "r01"))
    if with_policy:
        assert forged == 0, "r01's forged sense frames reached r00"
    else:
        assert forged > 0, "without the policy r01's frames should arrive: the channel is real"


def test_only_robot_x_may_speak_for_x(spawn: Callable[..., Node], ca: Path, mesh_config: tuple[Path, bool]) -> None:
    """r01 puts on r00's act key and on its own; the world must hear r00 and r01 each on their own key only."""
    config, with_policy = mesh_config
    act0, act1 = KEYS.act("r00"), KEYS.act("r01")
    world, dial = world_and(spawn, config, ca, ["--sub", KEYS.all_acts])
    spawn("r00", *dial, *tls(ca, "r00"), "--put", act0)
    r01 = spawn("r01", *dial, *tls(ca, "r01"), "--put", act0, "--put", act1)
    world.wait(sample(act0, "r00"), "r00's act")  # the positive control
    world.wait(sample(act1, "r01"), "r01's own act")  # r01 is in the swarm and heard on its own key
    r01.wait(matching(act0), "a route from r01 to the world's subscriber")
    c0 = world.count(sample(act0, "r00"))
    world.wait(sample(act0, "r00"), "more acts from r00", n=c0 + AFTER)
    forged = world.count(sample(act0, "r01"))
    if with_policy:
        assert forged == 0, "r01's forged acts for r00 reached the world"
    else:
        assert forged > 0, "without the policy r01's forged acts should arrive: the channel is real"


def test_only_robot_x_may_answer_for_x(spawn: Callable[..., Node], ca: Path, mesh_config: tuple[Path, bool]) -> None:
    """r01 serves r00's genome key too; a querier must get r00's answers and, with the policy, none of r01's."""
    config, with_policy = mesh_config
    g0, g1 = KEYS.genome("r00"), KEYS.genome("r01")
    world, dial = world_and(spawn, config, ca, ["--get", g0, "--get", g1])
    spawn("r00", *dial, *tls(ca, "r00"), "--queryable", g0)
    spawn("r01", *dial, *tls(ca, "r01"), "--queryable", g0, "--queryable", g1)
    world.wait(reply(g0, "r00"), "r00's reply")  # the positive control
    world.wait(reply(g1, "r01"), "r01's reply on its own key")  # r01 is reachable and answers for itself
    c0 = world.count(reply(g0, "r00"))
    world.wait(reply(g0, "r00"), "more replies from r00", n=c0 + AFTER)
    forged = world.count(reply(g0, "r01"))
    if with_policy:
        assert forged == 0, "r01 answered for r00"
    else:
        assert forged > 0, "without the policy r01's answers should arrive: the channel is real"


def test_the_sender_policy_alone_does_not_protect_the_receiver(spawn: Callable[..., Node], ca: Path,
                                                               mesh_policy: Path) -> None:
    """Where Zenoh enforces: only the forger r01 loads the policy, and its forged frames still reach r00.

    The policy's rules are ingress rules and Zenoh applies a process's rules only to its own links,
    so each receiver has to load it (test_only_the_world_may_send_sense_frames: r00 with it drops them).
    """
    sense = KEYS.sense("r00")
    plain = DEPLOY / "peer-mtls.json5"
    world, dial = world_and(spawn, plain, ca, ["--put", sense])
    r00 = spawn("r00", *dial, *tls(ca, "r00"), "--sub", sense)
    r01 = spawn("r01", *dial, "-c", str(mesh_policy), *tls(ca, "r01"), "--put", sense)  # the last -c wins
    r01.wait(matching(sense), "a route from r01 to r00's subscriber")
    r00.wait(sample(sense, "world"), "sense frame from the world")
    r00.wait(sample(sense, "r01"), "r01's frame (the policy on the sender does not stop it)")


def test_egress_rules_bind_the_sender_that_loads_them(spawn: Callable[..., Node], ca: Path, tmp_path: Path) -> None:
    """The other side of where Zenoh enforces: an egress deny rule stops the (honest) sender that has it.

    Useful as a safety net against one's own mistakes, never against a forger, who would not load it.
    """
    sense = KEYS.sense("r00")
    no_sense_out = ('access_control: {enabled: true, default_permission: "allow", '
                    'rules: [{id: "no-sense-out", permission: "deny", flows: ["egress"], messages: ["put"], '
                    f'key_exprs: ["{sense}"]}}], subjects: [{{id: "anyone"}}], '
                    'policies: [{rules: ["no-sense-out"], subjects: ["anyone"]}]},')
    text = (DEPLOY / "peer-mtls.json5").read_text()
    config = tmp_path / "egress-deny.json5"
    config.write_text("\n".join(no_sense_out if line.strip().startswith("// ACCESS_CONTROL") else line
                                for line in text.splitlines()))
    world, dial = world_and(spawn, DEPLOY / "peer-mtls.json5", ca, ["--put", sense])
    r00 = spawn("r00", *dial, *tls(ca, "r00"), "--sub", sense)
    r01 = spawn("r01", *dial, "-c", str(config), *tls(ca, "r01"), "--put", sense)
    r00.wait(sample(sense, "world"), "sense frame from the world")
    r01.wait(matching(sense), "a route from r01 to r00's subscriber")  # the rule does not hide the route...
    c0 = r00.count(sample(sense, "world"))
    r00.wait(sample(sense, "world"), "more frames from the world", n=c0 + AFTER)
    assert r00.count(sample(sense, "r01")) == 0  # ...it drops the puts on their way out


# ----------------------------------------------------------------------------- router per host
def test_router_checks_its_clients(spawn: Callable[..., Node], ca: Path, tmp_path: Path) -> None:
    """`swarm router` with the generated policy; world and robots are its clients (deploy/client.json5)."""
    config = make_acl(tmp_path / "router.json5", "--robots", str(ROBOTS), "--swarm", SWARM, "--relay", "router",
                      "--base", "deploy/router.json5")
    port = free_port()
    router = spawn("router", "-c", str(config), "-l", f"tls/127.0.0.1:{port}", *tls(ca, "router"),
                   command=[sys.executable, "-m", "swarm.cli", "router"])
    router.wait(lambda e: "router" in e, "router id", START_S)
    client = ["-c", str(DEPLOY / "client.json5"), "-e", f"tls/localhost:{port}"]
    sense, act0, act1 = KEYS.sense("r00"), KEYS.act("r00"), KEYS.act("r01")
    world = spawn("world", *client, *tls(ca, "world"), "--put", sense, "--sub", KEYS.all_acts)
    r00 = spawn("r00", *client, *tls(ca, "r00"), "--sub", sense, "--put", act0)
    r01 = spawn("r01", *client, *tls(ca, "r01"), "--put", sense, "--put", act0, "--put", act1)
    r00.wait(sample(sense, "world"), "sense frame from the world")
    world.wait(sample(act0, "r00"), "r00's act")
    world.wait(sample(act1, "r01"), "r01's own act")
    r01.wait(matching(sense), "a route for r01's forged frame")
    r01.wait(matching(act0), "a route for r01's forged act")
    c0, c1 = r00.count(sample(sense, "world")), world.count(sample(act0, "r00"))
    r00.wait(sample(sense, "world"), "more frames from the world", n=c0 + AFTER)
    world.wait(sample(act0, "r00"), "more acts from r00", n=c1 + AFTER)
    assert r00.count(sample(sense, "r01")) == 0
    assert world.count(sample(act0, "r01")) == 0


# ----------------------------------------------------------------------------- user and password
CREDENTIALS = DEPLOY / "credentials.example.txt"


def userpass(user: str | None, password: str | None) -> list[str]:
    flags = ["-c", str(DEPLOY / "peer-userpass.json5"),
             "--cfg", f'transport/auth/usrpwd/dictionary_file:"{CREDENTIALS}"']
    if user is not None:
        flags += ["--cfg", f"transport/auth/usrpwd/user:{json.dumps(user)}",
                  "--cfg", f"transport/auth/usrpwd/password:{json.dumps(password)}"]
    return flags


def example_password(user: str) -> str:
    return dict(line.split(":", 1) for line in CREDENTIALS.read_text().split())[user]


@pytest.mark.parametrize("user,password", [("r01", "not-the-password"), ("r99", "change-me-r99"), (None, None)],
                         ids=["wrong-password", "unknown-user", "no-credentials"])
def test_userpass_admits_only_the_right_password(spawn: Callable[..., Node], user: str | None,
                                                 password: str | None) -> None:
    """r00 with its password links and receives; a peer with bad credentials gets no link, a client no session."""
    sense = KEYS.sense("r00")
    port = free_port()
    world = spawn("world", *userpass("world", example_password("world")), "-l", f"tcp/127.0.0.1:{port}",
                  "--put", sense)
    world.wait(ready, "session", START_S)
    dial = ["-l", "tcp/127.0.0.1:0", "-e", f"tcp/127.0.0.1:{port}"]
    r00 = spawn("r00", *userpass("r00", example_password("r00")), *dial, "--sub", sense)
    bad = spawn("bad", *userpass(user, password), *dial, "--sub", sense, "--put", sense)
    bad_client = spawn("bad-client", *userpass(user, password), "--mode", "client", "-e", f"tcp/127.0.0.1:{port}",
                       "--cfg", "listen/endpoints:[]")
    r00.wait(sample(sense, "world"), "sense frame for the right password")  # the positive control
    first = bad_client.wait(lambda e: e["ev"] in ("ready", "error"), "session or error", START_S)[0]
    assert first["ev"] == "error", first
    bad.wait(ready, "session", START_S)
    time.sleep(max(0.0, REFUSED_S - (time.monotonic() - bad.started)))
    c0 = r00.count(sample(sense, "world"))
    r00.wait(sample(sense, "world"), "more frames", n=c0 + AFTER)
    assert bad.count(linked) == 0, bad.events
    assert bad.count(sample(sense, "world")) == 0
    assert r00.count(sample(sense, "bad")) == 0


def test_userpass_names_are_known_only_where_the_link_was_accepted(spawn: Callable[..., Node], tmp_path: Path) -> None:
    """Why the access-control policy goes with mTLS: with user/password, a policy by user name binds one way.

    The world accepts r00's link and so knows r00's name: r00's subscription reaches it and the world
    routes frames to r00. r00 dialled and never learns the world's name, so its policy drops them all,
    and the world's subscription to acts too (r00's act finds no subscriber).
    """
    base = tmp_path / "userpass-base.json5"
    base.write_text((DEPLOY / "peer-userpass.json5").read_text().rstrip().removesuffix("}") +
                    "  // ACCESS_CONTROL\n}\n")
    config = make_acl(tmp_path / "userpass-acl.json5", "--robots", str(ROBOTS), "--swarm", SWARM, "--by", "username",
                      "--base", str(base))
    sense, act = KEYS.sense("r00"), KEYS.act("r00")
    port = free_port()
    with_policy = ["-c", str(config)]
    world = spawn("world", *userpass("world", example_password("world")), *with_policy, "-l",
                  f"tcp/127.0.0.1:{port}", "--put", sense, "--sub", KEYS.all_acts)
    world.wait(ready, "session", START_S)
    r00 = spawn("r00", *userpass("r00", example_password("r00")), *with_policy, "-l", "tcp/127.0.0.1:0",
                "-e", f"tcp/127.0.0.1:{port}", "--sub", sense, "--put", act)
    world.wait(matching(sense), "r00's subscription at the world: the listener knows r00's name")
    time.sleep(REFUSED_S)  # 40 frames routed to r00 meanwhile
    assert r00.count(sample(sense, "world")) == 0
    assert r00.count(matching(act)) == 0


# ----------------------------------------------------------------------------- the real processes
@pytest.mark.slow
def test_a_real_swarm_runs_over_mtls_under_the_policy_bit_for_bit(ca: Path, tmp_path: Path) -> None:
    """`swarm world` and two `swarm robot` over the mTLS mesh with the policy: every frame and act
    passes (no act missing, nothing rejected) and the trace is the embedded engine's."""
    robots, steps, seed = 2, 60, 3
    config = make_acl(tmp_path / "swarm.json5", "--robots", str(robots), "--base", "deploy/peer-mtls.json5")
    run = ["--robots", str(robots), "--steps", str(steps), "--seed", str(seed), "--quiet"]
    port = free_port()
    world_cmd = [sys.executable, "-m", "swarm.cli", "world", *run, "--out", str(tmp_path / "world"),
                 "--start-timeout", "60", "-c", str(config), "-l", f"tls/127.0.0.1:{port}", *tls(ca, "world")]
    procs = [subprocess.Popen(world_cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for i in range(robots):
            rid = wire.robot_id(i, robots)
            cmd = [sys.executable, "-m", "swarm.cli", "robot", "--id", rid, *run, "-c", str(config),
                   "-l", "tls/127.0.0.1:0", "-e", f"tls/localhost:{port}", *tls(ca, rid)]
            procs.append(subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
        sim = subprocess.run([sys.executable, "-m", "swarm.cli", "sim", *run, "--out", str(tmp_path / "sim")],
                             cwd=ROOT, capture_output=True, timeout=120)
        assert sim.returncode == 0, sim.stderr
        # 120 s: the whole run takes about 6 s on an idle machine; the world gives up after 60 s without robots
        assert procs[0].wait(120) == 0
        for p in procs[1:]:
            assert p.wait(30) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    distributed = json.loads((tmp_path / "world" / "summary.json").read_text())
    embedded = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert distributed["ticks_run"] == steps and distributed["missing_ticks"] == []
    assert distributed["world_received"]["act"] == robots * steps and not distributed["world_rejected"]
    assert distributed["trace_sha256"] == embedded["trace_sha256"]


@pytest.mark.slow
def test_swarm_run_over_mutual_tls_equals_sim(ca: Path, tmp_path: Path) -> None:
    """`swarm run --tls-dir`: every process presents its own certificate over TLS-only links, same result."""
    args = ["--robots", str(ROBOTS), "--steps", "300", "--seed", "3", "--quiet"]
    swarm = [sys.executable, "-m", "swarm.cli"]
    subprocess.run([*swarm, "sim", *args, "--out", str(tmp_path / "sim")], check=True, capture_output=True,
                   timeout=300)
    run = subprocess.run([*swarm, "run", "--tls-dir", str(ca), *args, "--out", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    s_run = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s_run["trace_sha256"] == json.loads((tmp_path / "sim" / "summary.json").read_text())["trace_sha256"]
    assert json.loads((tmp_path / "run" / "processes.json").read_text())["endpoint"].startswith("tls/")
    # a swarm bigger than the folder's identities is refused up front, in one line
    bad = subprocess.run([*swarm, "run", "--tls-dir", str(ca), "--robots", str(ROBOTS + 1), "--steps", "10",
                          "--out", str(tmp_path / "bad")], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--tls-dir" in bad.stderr and "Traceback" not in bad.stderr
