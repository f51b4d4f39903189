import numpy as np

from swarm.conformance import check_seed_determinism
from swarm.params import BrainParams


def test_same_seed_same_trace_another_seed_another(clean):
    a = check_seed_determinism(clean, BrainParams(), seed=1, steps=400)
    b = check_seed_determinism(clean, BrainParams(), seed=2, steps=400)
    assert a != b


def test_random_policy_is_deterministic_too(clean):
    check_seed_determinism(clean, BrainParams(policy="random"), seed=3, steps=400)


def test_the_check_compares_with_a_run_in_another_process(clean, monkeypatch):
    """The second run is a fresh interpreter's: a parent whose runs agree only with each other fails."""
    import pytest

    from swarm import conformance

    monkeypatch.setattr(conformance, "dirt_trace", lambda *args: np.zeros(50))  # the parent's two runs only
    with pytest.raises(AssertionError, match="another process differs"):
        check_seed_determinism(clean, BrainParams(), seed=1, steps=50)


def test_the_recorded_trace_is_the_worlds_total_dirt_tick_by_tick(clean, tmp_path):
    """Every equivalence test compares two recorder outputs; this one ties the recorder to the world."""
    import numpy as np

    from swarm.conformance import dirt_trace
    from swarm.engine import simulate

    scenario = clean.with_overrides(robots=5)
    simulate(scenario, BrainParams(), 4, 300, out=tmp_path)
    np.testing.assert_array_equal(np.load(tmp_path / "trace.npy"), dirt_trace(scenario, BrainParams(), 4, 300))
