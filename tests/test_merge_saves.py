"""The merge of a robot that left no robot.json of its last life: a robot writes robot.json only on its way out,
so one SIGKILLed (or on a host that lost power) and not restarted has only its saves and births.log. Its lineage
and counters are taken from those, not lost (lineage.csv lacked every birth of such a robot, or those of its last
life when an earlier one had exited cleanly)."""

import csv
import json
import subprocess
import sys
from pathlib import Path

from swarm.brain import Birth, Body, Brains
from swarm.params import BrainParams
from swarm.robot_service import RobotConfig, RobotNode
from swarm.transport import MemoryBus, MemoryTransport, ThreadInbox
from worldsim.scenario import load_scenario


def _world_folder(tmp_path: Path) -> str:
    """A finished world's folder of a 3-robot run (a sim's, marked distributed, as test_cli's merges do); its
    run id."""
    r = subprocess.run([sys.executable, "-m", "swarm.cli", "sim", "--steps", "20", "--robots", "3", "--out",
                        str(tmp_path), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    config = json.loads((tmp_path / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "engine": "distributed"}))
    return config["run_id"]


def _robot(tmp_path: Path, run_id: str) -> RobotNode:
    body = Body.of(load_scenario("clean").with_overrides(robots=3))
    node = RobotNode(MemoryTransport(MemoryBus()), Brains([1], BrainParams(), body, 1),
                     RobotConfig(rid="r01", state_dir=tmp_path / "robots" / "r01", run_id=run_id))
    node.controls = ThreadInbox()  # run() makes it; save_summary counts what it dropped
    return node


def _merge(tmp_path: Path) -> tuple[dict, list[dict], str]:
    r = subprocess.run([sys.executable, "-m", "swarm.cli", "merge", str(tmp_path)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "lineage.csv", newline="") as fh:
        lineage = [row for row in csv.DictReader(fh) if row["robot"] == "1"]
    return json.loads((tmp_path / "summary.json").read_text()), lineage, r.stderr


def _born(node: RobotNode, tick: int) -> None:
    b = node.brains
    b.generation[0] += 1
    b.births.append(Birth(tick, 1, int(b.generation[0]), (f"r1.{tick}", "r0.0")))
    node.last_tick = tick


def test_a_robot_killed_before_it_wrote_robot_json_keeps_its_lineage_and_counters(tmp_path: Path) -> None:
    node = _robot(tmp_path, _world_folder(tmp_path))
    for tick in (3, 7, 12):
        _born(node, tick)
        node.counters["queries_made"] += 2
        node.persist()  # saved at every birth, as a running robot does; then SIGKILL: no robot.json
    assert not (tmp_path / "robots" / "r01" / "robot.json").exists()
    summary, lineage, err = _merge(tmp_path)
    assert [int(row["tick"]) for row in lineage] == [3, 7, 12]
    assert summary["genome_queries_made"]["r01"] == 6 and summary["robots_reporting"] == 1
    assert summary["robots_reported_by_their_save"] == ["r01"]
    assert "robots/r01 has no robot.json of its last life" in err and "(tick 12)" in err


def test_a_robot_killed_in_a_later_life_is_merged_from_its_last_save_not_an_earlier_robot_json(
        tmp_path: Path) -> None:
    node = _robot(tmp_path, _world_folder(tmp_path))
    _born(node, 3)
    node.persist()
    node.save_summary()  # a life that exited cleanly: robot.json with one birth
    summary, lineage, _ = _merge(tmp_path)
    assert len(lineage) == 1 and summary.get("robots_reported_by_their_save", []) == []  # robot.json: the newest
    _born(node, 9)  # the next life (resumed) is born again, saves, and is SIGKILLed
    node.counters["queries_made"] = 5
    node.persist()
    summary, lineage, _ = _merge(tmp_path)
    assert [int(row["tick"]) for row in lineage] == [3, 9]  # robot.json names the first birth only
    assert summary["genome_queries_made"]["r01"] == 5 and summary["robots_reported_by_their_save"] == ["r01"]
    node.persist()
    node.save_summary()  # a clean exit after the save: robot.json is that save's again
    summary, lineage, _ = _merge(tmp_path)
    assert len(lineage) == 2 and summary["robots_reported_by_their_save"] == []
