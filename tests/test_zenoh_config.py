import argparse
from pathlib import Path

import pytest

from swarm.zenoh_transport import ZenohConfigError, add_zenoh_arguments, config_from_args

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def parse(*argv):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return config_from_args(p.parse_args(list(argv)))


def test_standard_flags_become_a_config():
    conf = parse("-e", "tcp/10.0.0.1:7447", "-l", "tcp/0.0.0.0:7448", "--cfg", "transport/link/tx/lease:2000")
    text = str(conf)
    assert "tcp/10.0.0.1:7447" in text and "tcp/0.0.0.0:7448" in text
    assert '"peer"' in conf.get_json("mode")
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/link/tx/lease") == "2000"


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_every_shipped_config_loads(path):
    conf = parse("-c", str(path))
    assert conf.get_json("mode")


@pytest.mark.parametrize("argv,message", [
    (["-c", "/nonexistent.json5"], "does not exist"),
    (["--cfg", "no-colon-here"], "KEY:VALUE"),
    (["--cfg", "mode:not json"], "bad zenoh configuration"),
])
def test_bad_zenoh_flags_are_user_errors(argv, message):
    with pytest.raises(ZenohConfigError, match=message):
        parse(*argv)
