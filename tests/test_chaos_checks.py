"""`swarm chaos`'s checks fail on the faults they are there to catch (an audit made each fault happen in a real
run; here each is written as the files such a run leaves, without a swarm)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from swarm.chaos import ChaosRun

ROBOTS = ["r00", "r01", "r02"]


def _write_run(out: Path, members: list[dict[str, Any]], summary: dict[str, Any] | None = None,
               lineage: list[tuple[int, int, int, str, str]] | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps({"final_tick": 900, "ticks_run": 900, "tick_wait_max_ms": 40.0,
                                                  "tick_wait_p50_ms": 4.0, "mode": "lockstep", "restarts": 0,
                                                  "dead": [], **(summary or {})}))
    (out / "membership.jsonl").write_text("".join(json.dumps(m) + "\n" for m in members))
    rows = "".join(f"{t},{r},{g},{a},{b}\n" for t, r, g, a, b in lineage or [])
    (out / "lineage.csv").write_text("tick,robot,generation,parent_a,parent_b\n" + rows)


def _joins(robots: list[str], t: float = 100.0) -> list[dict[str, Any]]:
    return [{"t": t, "tick": 0, "robot": r, "joined": True} for r in robots]


def _log(*events: dict[str, Any]) -> list[dict[str, Any]]:
    return [{"event": "started", "t": 99.0}, *events, {"event": "stopping", "t": 200.0}]


def test_a_robot_the_world_never_saw_is_missing_at_the_end(tmp_path: Path) -> None:
    """r02 never joined (it never started, or was marked dead before it linked): the check read only the robots
    in membership.jsonl, so a swarm short of a robot from the start passed every_robot_there_at_the_end."""
    _write_run(tmp_path, _joins(["r00", "r01"]))
    run = ChaosRun(tmp_path, [], [], robots=ROBOTS)
    run.log = _log()
    report = run.check(dict.fromkeys(["r00", "r01", "world"], 0.1), 130)
    assert report["missing_at_end"] == ["r02"]
    assert report["ok"]["every_robot_there_at_the_end"] is False
