"""A `swarm run` stopped (Ctrl-C, SIGTERM: the launcher's handler raises KeyboardInterrupt) before its world
was spawned, in process: no child is started before the stop."""

from pathlib import Path

import pytest

from swarm import launcher
from swarm.endpoints import Network
from swarm.engine import simulate
from swarm.recorder import write_json_atomic
from swarm.runargs import base_params
from swarm.runconfig import RunSpec
from worldsim.scenario import Scenario


def test_a_resume_stopped_before_its_world_started_merges_the_run_it_holds(
        tmp_path: Path, clean: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """A resume keeps the folder's summary.json, so a stop before the world was spawned (seen with --router: a
    SIGTERM while the launcher waited for its router to listen) went on to the merge, which read the world's
    rss_max with no world: AttributeError ('NoneType' object has no attribute 'rss_max'), exit status 1."""
    scenario = clean.with_overrides(robots=2)
    params = base_params(scenario)
    spec = RunSpec(scenario, params, 1, 20, 10)
    out = tmp_path / "run"
    simulate(scenario, params, 1, 20, out=out, log_every=10)  # the results an earlier, interrupted run left
    write_json_atomic(out / "run_config.json", spec.to_config("distributed", swarm="stopped"))

    def stopped(self: Network, robots: int) -> None:  # the signal comes while the launcher is in there
        raise KeyboardInterrupt

    monkeypatch.setattr(Network, "own_mesh", stopped)
    summary = launcher.run_swarm(spec, out, swarm="stopped", resume=True)
    assert summary["interrupted"] and summary["world_rss_mb"] is None and summary["processes"] == 0
