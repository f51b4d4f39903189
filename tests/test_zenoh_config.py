import argparse
import configparser
import json
import os
import shlex
from pathlib import Path

import pytest
import zenoh

from swarm.cli import build_parser
from swarm.zenoh_config import (
    DEFAULT_RUNTIME,
    ZenohConfigError,
    add_zenoh_arguments,
    child_zenoh_flags,
    config_from_args,
    tune_runtime,
)

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
CONFIGS = sorted(DEPLOY.rglob("*.json5"))
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
TLS_CONFIGS = {"peer-mtls.json5", "peer-mtls-acl.example.json5", "router.json5", "client.json5"}


def parse(*argv: str) -> zenoh.Config:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return config_from_args(p.parse_args(list(argv)))


def test_standard_flags_become_a_config() -> None:
    conf = parse("-e", "tcp/10.0.0.1:7447", "-l", "tcp/0.0.0.0:7448", "--cfg", "transport/link/tx/lease:2000")
    text = str(conf)
    assert "tcp/10.0.0.1:7447" in text and "tcp/0.0.0.0:7448" in text
    assert '"peer"' in conf.get_json("mode")
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/link/tx/lease") == "2000"


def test_one_peer_of_each_pair_dials_the_other_with_or_without_a_shipped_config() -> None:
    """Not both at once (Zenoh's default): the raced links cost a 100-robot mesh 2% of its genome queries."""
    greater = {"to_router": "always", "to_peer": "greater-zid"}
    assert json.loads(parse().get_json("scouting/gossip/autoconnect_strategy"))["peer"] == greater
    multicast = parse("--multicast-scouting").get_json("scouting/multicast/autoconnect_strategy")
    assert json.loads(multicast)["peer"] == greater
    for path in CONFIGS:
        if json.loads(zenoh.Config.from_file(str(path)).get_json("mode")) == "peer":
            strategy = json.loads(parse("-c", str(path)).get_json("scouting/gossip/autoconnect_strategy"))
            assert strategy["peer"] == greater, path.name


def test_zenoh_drops_a_message_over_twice_the_largest_payload_with_or_without_a_shipped_config() -> None:
    """Zenoh's default (1 GiB) let one put from anyone cost every process it reached that much memory, kept."""
    from swarm.wire import MAX_LARGE

    assert json.loads(parse().get_json("transport/link/rx/max_message_size")) == 2 * MAX_LARGE
    for path in CONFIGS:
        assert json.loads(parse("-c", str(path)).get_json("transport/link/rx/max_message_size")) == 2 * MAX_LARGE, \
            path.name


def test_a_dial_gives_up_after_8_s_and_the_next_comes_within_2_with_or_without_a_shipped_config() -> None:
    """With Zenoh's 10 s and 4 s, a dial begun behind a silent cut missed its heal by up to 7 s
    (tests/test_multihost.py heals at that moment and measures it)."""
    from swarm.zenoh_config import OPEN_TIMEOUT_MS

    assert OPEN_TIMEOUT_MS == 8000
    for conf, name in [(parse(), "no -c"), *((parse("-c", str(path)), path.name) for path in CONFIGS)]:
        assert json.loads(conf.get_json("transport/unicast/open_timeout")) == OPEN_TIMEOUT_MS, name
        retry = json.loads(conf.get_json("connect/retry"))
        assert (retry["period_init_ms"], retry["period_max_ms"]) == (200, 2000), name


def test_a_message_over_the_limit_is_dropped_and_the_link_stays() -> None:
    """What the limit relies on: Zenoh drops the message, not the link (eclipse-zenoh 1.10)."""
    import threading

    from swarm.endpoints import free_port
    from swarm.wire import MAX_LARGE

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    receiver, sender = zenoh.open(parse("-l", endpoint)), zenoh.open(parse("-e", endpoint, "-l", "tcp/127.0.0.1:0"))
    sizes, small_came = [], threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        sizes.append(len(sample.payload.to_bytes()))
        if sizes[-1] == 10:
            small_came.set()

    try:
        receiver.declare_subscriber("limit/test", on_sample)
        publisher = sender.declare_publisher("limit/test", congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(100):  # until the link is up and the subscription known: a first small put comes through
            publisher.put(b"1")
            if sizes:
                break
            small_came.wait(0.05)
        publisher.put(b"x" * (2 * MAX_LARGE + 1))
        publisher.put(b"y" * MAX_LARGE)  # the protocol's largest payload still comes
        publisher.put(b"z" * 10)
        assert small_came.wait(10.0)  # s: far longer than 4 MiB takes over loopback
        assert 2 * MAX_LARGE + 1 not in sizes and MAX_LARGE in sizes
    finally:
        sender.close()
        receiver.close()


@pytest.mark.parametrize("command", ["watch", "inject"])
def test_a_process_that_only_watches_dials_every_peer(command: str) -> None:
    """swarm watch listens on loopback by default: from another host, robots of a greater Zenoh id could
    never dial it back, and their status would never reach it."""
    if command == "watch":
        args = build_parser().parse_args(["watch"])
    else:
        from swarm.injector import build_parser as injector_parser

        args = injector_parser().parse_args(["--target", "r00"])
    strategy = json.loads(config_from_args(args).get_json("scouting/gossip/autoconnect_strategy"))
    assert strategy["peer"] == {"to_router": "always", "to_peer": "always"}


def test_deploy_ships_every_config_the_docs_name() -> None:
    names = {p.name for p in CONFIGS}
    assert {"peer-loopback.json5", "peer-userpass.json5"} | TLS_CONFIGS <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path: Path) -> None:
    """Each file loads as Zenoh reads it (Config.from_file) and through our -c flag, in the mode its name says."""
    conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    assert json.loads(parse("-c", str(path)).get_json("mode")) == mode
    assert mode == {"router.json5": "router", "client.json5": "client"}.get(path.name, "peer")
    acl = json.loads(conf.get_json("access_control"))
    if path.name in TLS_CONFIGS:  # TLS only, both sides show a certificate: nobody joins over plain tcp
        assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    if "acl" in path.name:  # a generated policy: on, and deny what it does not name
        assert acl["enabled"] is True and acl["default_permission"] == "deny" and acl["subjects"]
    else:
        assert acl["enabled"] is False


@pytest.mark.parametrize("argv,message", [
    (["-c", "/nonexistent.json5"], "does not exist"),
    (["--cfg", "no-colon-here"], "KEY:VALUE"),
    (["--cfg", "mode:not json"], "--cfg 'mode:not json': expected array"),
    (["--cfg", 'mode:"martian"'], "unknown variant `martian`"),
    (["-e", "garbage"], "bad endpoint 'garbage': no Zenoh protocol 'garbage'"),
    (["-l", "tcp/127.0.0.1"], "cannot listen on tcp/127.0.0.1: give an address and a port"),  # every process's
    (["-e", "tcp/127.0.0.1"], "cannot connect to tcp/127.0.0.1: give a host and a port"),  # it dialled nothing
    (["-e", "tcp/127.0.0.1:0"], "cannot connect to tcp/127.0.0.1:0: give a host and a port from 1"),  # no port 0
    (["--cfg", "nonexistent/key:3"], r"--cfg 'nonexistent/key:3': unknown key$"),  # not Str("unknown key")
])
def test_bad_zenoh_flags_are_user_errors(argv: list[str], message: str) -> None:
    with pytest.raises(ZenohConfigError, match=message) as caught:
        parse(*argv)
    assert ".cargo" not in str(caught.value) and "\\n" not in str(caught.value)  # Zenoh's words, not its wrapping
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("text,message", [
    ('{ mode: "peer", ', "line 1, column 17: expected identifier or string"),  # Zenoh draws this over 6 lines
    ('{\n  mode: "peer",\n  listen: ,\n}', "line 3, column 11: expected array, boolean, null, number, object, or "
                                             "string"),
    ('{ mode: "martian" }', "line 1, column 9: unknown variant `martian`, expected one of `router`, `peer`, `client`"),
    ("'s'", 'line 1, column 1: invalid type: string "s", expected struct Config'),  # not cut at the escaped quote
    ("[1, 2]", "a Zenoh config is a JSON5 object, this file holds a list"),  # not "expected An hex string"
    ('["abc"]', "a Zenoh config is a JSON5 object, this file holds a list"),  # Zenoh takes it: id abc
    ("[]", "a Zenoh config is a JSON5 object, this file holds a list"),
    ('"peer"', "a Zenoh config is a JSON5 object, this file holds a string"),
    ("3", "a Zenoh config is a JSON5 object, this file holds a number"),
    ("", "Empty config file"),
])
def test_a_config_file_zenoh_refuses_is_one_line_naming_the_file(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.json5"
    path.write_text(text)
    with pytest.raises(ZenohConfigError) as caught:
        parse("-c", str(path))
    said = str(caught.value)
    assert said.startswith(f"-c {path}: {message}") and "\n" not in said and ".cargo" not in said, said


def test_a_json5_config_file_still_loads(tmp_path: Path) -> None:
    """Comments and bare keys are JSON5, not JSON: the top-level check leaves such a file to Zenoh."""
    path = tmp_path / "ok.json5"
    path.write_text('// a comment\n{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] }, }\n')
    assert json.loads(parse("-c", str(path)).get_json("mode")) == "client"


def test_a_session_that_cannot_open_is_a_user_error_naming_the_endpoints() -> None:
    from swarm.zenoh_transport import ZenohTransport

    with pytest.raises(ZenohConfigError, match="cannot open a Zenoh session: invalid port value.*-l/--listen"):
        ZenohTransport(parse("--cfg", 'listen/endpoints:["tcp/127.0.0.1:99999"]'))  # flags are refused before


def exec_start(unit: Path, instance: str) -> list[str]:
    """The unit's ExecStart as systemd would split it: continuation lines joined, %i and %% replaced."""
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # systemd keys are case-sensitive
    parser.read_string(unit.read_text())
    assert parser["Unit"]["Description"] and parser["Install"]["WantedBy"]
    line = parser["Service"]["ExecStart"].replace("\\\n", " ")
    line = line.replace("%i", instance).replace("%%", "\0")
    assert "%" not in line, "a systemd specifier the test does not know"
    return [word.replace("\0", "%") for word in shlex.split(line)]


def test_deploy_ships_the_three_units() -> None:
    assert [u.name for u in UNITS] == ["swarm-robot@.service", "swarm-router.service", "swarm-world.service"]


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_unit_runs_a_command_line_the_cli_accepts(unit: Path) -> None:
    """ExecStart parses with swarm's own parser, and its zenoh flags build a config from the deploy/ template
    that the unit's /etc/asico copy is made from, so a misspelt --cfg key fails here and not on a robot."""
    instance = "r07" if "@" in unit.name else ""
    argv = exec_start(unit, instance)
    assert argv[0].endswith("/swarm")
    args = build_parser().parse_args(argv[1:])
    assert args.command == unit.name.removeprefix("swarm-").split("@")[0].removesuffix(".service")
    assert args.config is not None and str(args.config).startswith("/etc/asico/")
    args.config = DEPLOY / ("router.json5" if args.command == "router" else "peer-mtls.json5")
    conf = config_from_args(args)
    if args.command != "router":  # world and robots name their own certificate: it is who they are
        who = "r07" if args.command == "robot" else "world"
        for key in ["listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key"]:
            assert f"/etc/asico/tls/{who}/" in conf.get_json(f"transport/link/tls/{key}")
    if args.command == "robot":
        assert args.id == "r07" and args.state_dir == Path("/var/lib/asico/r07")


def test_a_session_that_does_not_close_in_time_is_one_line_not_a_crash(capsys: pytest.CaptureFixture[str]) -> None:
    """Under a heavy load Zenoh's close gives up ("close operation timed out!"); a robot must still exit
    with the status it meant (3, 0), not a traceback and status 1 its supervisor takes for a crash. The
    timeout cannot be made on demand, so a session stands in for it here; a real one closes as usual."""
    from swarm.zenoh_transport import close_session

    class TimesOut:
        def close(self) -> None:
            raise zenoh.ZError("close operation timed out! at /root/.cargo/zenoh/src/api/builders/close.rs:135.")

    close_session(TimesOut())
    assert capsys.readouterr().err == ("zenoh: the session did not close cleanly (close operation timed out!); "
                                       "exiting anyway\n")
    conf = zenoh.Config.from_json5('{"mode": "peer", "scouting": {"multicast": {"enabled": false}}, '
                                   '"listen": {"endpoints": []}}')
    session = zenoh.open(conf)
    close_session(session)
    assert capsys.readouterr().err == "" and session.is_closed()


def test_shared_memory_is_off_with_or_without_a_shipped_config() -> None:
    """A receiver over SHM kept each local sender's ~20 MB segment mapped for life (zenoh#2787). Without -c our
    flags turn it off; with -c the file decides, and every shipped file turns it off itself."""
    assert json.loads(parse().get_json("transport/shared_memory/enabled")) is False
    for path in CONFIGS:
        assert json.loads(parse("-c", str(path)).get_json("transport/shared_memory/enabled")) is False, path.name


def test_lease_ms_sets_the_link_lease_and_is_passed_on_to_every_child() -> None:
    conf = parse("--lease-ms", "2000")
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2000
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    flags = child_zenoh_flags(p.parse_args(["--lease-ms", "2000", "-e", "tcp/10.0.0.1:7447"]))
    assert flags == ["--lease-ms", "2000"]  # the lease, not the launcher's own endpoints


def test_multicast_scouting_is_honoured_with_a_config_file_too() -> None:
    loopback = str(DEPLOY / "peer-loopback.json5")  # a file that turns multicast off
    assert json.loads(parse("-c", loopback).get_json("scouting/multicast/enabled")) is False
    assert json.loads(parse("-c", loopback, "--multicast-scouting").get_json("scouting/multicast/enabled")) is True
    assert json.loads(parse("--multicast-scouting").get_json("scouting/multicast/enabled")) is True


def test_a_client_listens_nowhere_by_default_but_a_peer_does() -> None:
    """A client dials its router; the launcher's default listen endpoint is a peer's."""
    listen = json.loads(parse("--mode", "client").get_json("listen/endpoints"))
    # untouched, Zenoh's default is per mode ({"router": [...], "peer": [...]}): none for a client
    assert listen == [] or (isinstance(listen, dict) and not listen.get("client")), listen
    assert json.loads(parse("--mode", "peer").get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(parse("--mode", "client", "-l", "tcp/127.0.0.1:0").get_json("listen/endpoints")) == \
        ["tcp/127.0.0.1:0"]  # one it is told to, it does


def test_a_users_zenoh_runtime_setting_is_left_as_it_is(monkeypatch: pytest.MonkeyPatch) -> None:
    mine = "(app: (worker_threads: 3))"
    monkeypatch.setenv("ZENOH_RUNTIME", mine)
    tune_runtime()
    assert os.environ["ZENOH_RUNTIME"] == mine
    monkeypatch.delenv("ZENOH_RUNTIME")  # monkeypatch restores the caller's value after the test
    tune_runtime()
    assert os.environ["ZENOH_RUNTIME"] == DEFAULT_RUNTIME


def test_the_lease_the_identity_checks_wait_out_is_the_one_the_session_gets(tmp_path: Path) -> None:
    """A robot and a world wait a lease and a second for a killed process's token to go: the lease was read from
    --lease-ms alone, so one of 30 s given with --cfg or -c was waited 11 s."""
    from swarm.zenoh_config import lease_seconds

    def lease(*argv: str) -> float:
        p = argparse.ArgumentParser()
        add_zenoh_arguments(p)
        return lease_seconds(p.parse_args(list(argv)))

    assert lease() == 10.0  # Zenoh's
    assert lease("--lease-ms", "2000") == 2.0
    assert lease("--cfg", "transport/link/tx/lease:30000") == 30.0
    conf = tmp_path / "z.json5"
    conf.write_text('{mode: "peer", transport: {link: {tx: {lease: 25000}}}}')
    assert lease("-c", str(conf)) == 25.0
    assert lease("--cfg", "transport/link/tx/lease:30000", "--lease-ms", "2000") == 30.0  # --cfg last, as the session
