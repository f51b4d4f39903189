from pathlib import Path

import numpy as np
import pytest

from swarm.conformance import check_seed_determinism
from swarm.params import BrainParams
from worldsim.scenario import Scenario


def test_same_seed_same_trace_another_seed_another(clean: Scenario) -> None:
    a = check_seed_determinism(clean, BrainParams(), seed=1, steps=400)
    b = check_seed_determinism(clean, BrainParams(), seed=2, steps=400)
    assert a != b


def test_random_policy_is_deterministic_too(clean: Scenario) -> None:
    check_seed_determinism(clean, BrainParams(policy="random"), seed=3, steps=400)


def test_the_check_compares_with_a_run_in_another_process(clean: Scenario, monkeypatch: pytest.MonkeyPatch) -> None:
    """The second run is a fresh interpreter's: a parent whose runs agree only with each other fails."""

    from swarm import conformance

    monkeypatch.setattr(conformance, "dirt_trace", lambda *args: np.zeros(50))  # the parent's two runs only
    with pytest.raises(AssertionError, match="another process differs"):
        check_seed_determinism(clean, BrainParams(), seed=1, steps=50)


def test_the_recorded_trace_is_the_worlds_total_dirt_tick_by_tick(clean: Scenario, tmp_path: Path) -> None:
    """Every equivalence test compares two recorder outputs; this one ties the recorder to the world."""
    import numpy as np

    from swarm.conformance import dirt_trace
    from swarm.engine import simulate

    scenario = clean.with_overrides(robots=5)
    simulate(scenario, BrainParams(), 4, 300, out=tmp_path)
    np.testing.assert_array_equal(np.load(tmp_path / "trace.npy"), dirt_trace(scenario, BrainParams(), 4, 300))



def test_a_seed_gives_the_same_trace_on_every_machine() -> None:
    """swarm.conformance.REFERENCE_TRACES were measured on one machine; every other must give them too
    (docs/algorithm.md, "Arithmetic"): a CI on another CPU, C library or numpy build that fails here gives users
    other runs for the same seed. An intended change of the algorithm changes them, and says so in its commit."""
    from swarm.conformance import check_reference_traces

    assert check_reference_traces() == {}


def test_swarm_check_runs_every_check_and_says_so(tmp_path: Path) -> None:
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "swarm.cli", "check"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "ok: 3 of 3 reference runs (3000 ticks each) give their trace here" and len(lines) == 3
    assert all(line.startswith("ok: ") for line in lines)


def test_a_wrong_reference_trace_fails_swarm_check(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from swarm import conformance

    key = next(iter(conformance.REFERENCE_TRACES))
    monkeypatch.setitem(conformance.REFERENCE_TRACES, key, "0" * 64)
    monkeypatch.setattr(conformance, "check_seed_determinism", lambda *args: "")  # the other two: not this test's
    monkeypatch.setattr(conformance, "check_bank_equivalence", lambda *args: 0)
    assert conformance.run_checks() == 1
    out = capsys.readouterr().out
    assert f"FAILED: {key[0]} {key[1]} seed {key[2]}" in out and "FAILED: 2 of 3 reference runs" in out
