"""A `swarm run` stopped (Ctrl-C, SIGTERM: the launcher's handler raises KeyboardInterrupt) before its world
was spawned, in process: no child is started before the stop."""

import json
import os
import signal
import time
from pathlib import Path

import pytest

from swarm import launcher, merge
from swarm.endpoints import LaunchError, Network
from swarm.engine import simulate
from swarm.recorder import write_json_atomic
from swarm.runargs import base_params
from swarm.runconfig import RunSpec
from worldsim.scenario import Scenario


def _an_earlier_run(tmp_path: Path, clean: Scenario) -> tuple[RunSpec, Path]:
    """The results an earlier, interrupted run left, which a `--resume` keeps: its summary.json is merged."""
    scenario = clean.with_overrides(robots=2)
    params = base_params(scenario)
    spec = RunSpec(scenario, params, 1, 20, 10)
    out = tmp_path / "run"
    simulate(scenario, params, 1, 20, out=out, log_every=10)
    write_json_atomic(out / "run_config.json", spec.to_config("distributed", swarm="stopped"))
    return spec, out


def test_a_resume_stopped_before_its_world_started_merges_the_run_it_holds(
        tmp_path: Path, clean: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """A resume keeps the folder's summary.json, so a stop before the world was spawned (seen with --router: a
    SIGTERM while the launcher waited for its router to listen) went on to the merge, which read the world's
    rss_max with no world: AttributeError ('NoneType' object has no attribute 'rss_max'), exit status 1."""
    spec, out = _an_earlier_run(tmp_path, clean)

    def stopped(self: Network, robots: int) -> None:  # the signal comes while the launcher is in there
        raise KeyboardInterrupt

    monkeypatch.setattr(Network, "own_mesh", stopped)
    summary = launcher.run_swarm(spec, out, swarm="stopped", resume=True)
    assert summary["interrupted"] and summary["world_rss_mb"] is None and summary["processes"] == 0


class KilledOutright(Exception):
    """What SIGTERM's default would do to the launcher: stands for it here, so the test process lives on."""


@pytest.mark.parametrize("second", [signal.SIGINT, signal.SIGTERM])
def test_a_second_stop_during_the_merge_does_not_cut_it_short(
        tmp_path: Path, clean: Scenario, monkeypatch: pytest.MonkeyPatch, second: int) -> None:
    """The launcher's handlers were put back before the merge: a second Ctrl-C there (the user's, while the
    first one's stop ended) raised out of the merge ('swarm: interrupted', summary.json the world's alone, not
    merged, no "interrupted"), and a SIGTERM killed the launcher outright. The merge now runs to its end."""
    spec, out = _an_earlier_run(tmp_path, clean)

    def stopped(self: Network, robots: int) -> None:  # the first stop
        raise KeyboardInterrupt

    def killed(signum: int, frame: object) -> None:
        raise KilledOutright

    real_merge = merge.merge_run

    def merge_stopped_again(*args: object, **kwargs: object) -> dict:
        os.kill(os.getpid(), second)  # the second stop, as the merge runs
        time.sleep(0.05)  # the handler runs at the next bytecode: well before this ends
        return real_merge(*args, **kwargs)

    monkeypatch.setattr(Network, "own_mesh", stopped)
    monkeypatch.setattr(merge, "merge_run", merge_stopped_again)
    old_term = signal.signal(signal.SIGTERM, killed)
    try:
        summary = launcher.run_swarm(spec, out, swarm="stopped", resume=True)
    except (KeyboardInterrupt, KilledOutright) as exc:  # caught: a KeyboardInterrupt would end the whole session
        pytest.fail(f"the second stop cut the merge short: {type(exc).__name__}")
    finally:
        signal.signal(signal.SIGTERM, old_term)
    assert summary["interrupted"]
    written = json.loads((out / "summary.json").read_text())
    assert written["interrupted"] and written["engine"] == "distributed"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers are back after the merge


def test_a_sighup_stops_the_run_and_merges_what_it_wrote(
        tmp_path: Path, clean: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """A closed terminal's SIGHUP killed the launcher outright (its children stopped on their parent-death
    signals, but nothing was merged and nothing said): it now stops the run as Ctrl-C does."""
    spec, out = _an_earlier_run(tmp_path, clean)

    def hung_up(self: Network, robots: int) -> None:
        os.kill(os.getpid(), signal.SIGHUP)
        time.sleep(0.05)  # the handler runs at the next bytecode

    def killed(signum: int, frame: object) -> None:
        raise KilledOutright

    monkeypatch.setattr(Network, "own_mesh", hung_up)
    old_hup = signal.signal(signal.SIGHUP, killed)  # stands for the default, which would end this test process
    try:
        summary = launcher.run_swarm(spec, out, swarm="stopped", resume=True)
    except KilledOutright:
        pytest.fail("SIGHUP killed the launcher outright")
    finally:
        signal.signal(signal.SIGHUP, old_hup)
    assert summary["interrupted"] and json.loads((out / "summary.json").read_text())["interrupted"]


def test_a_launch_error_gives_the_stop_handlers_back(tmp_path: Path, clean: Scenario,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The handlers were given back only on the way to the merge: a LaunchError (no free port, a world that
    never listened) left SIGINT, SIGTERM and SIGHUP noted and swallowed for the rest of the process."""
    spec, out = _an_earlier_run(tmp_path, clean)

    def no_ports(self: Network, robots: int) -> None:
        raise LaunchError("no free ports")

    monkeypatch.setattr(Network, "own_mesh", no_ports)
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    with pytest.raises(LaunchError):
        launcher.run_swarm(spec, out, swarm="stopped", resume=True)
    assert {s: signal.getsignal(s) for s in before} == before
