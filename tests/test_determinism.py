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


PINNED = {  # (scenario, policy, seed) -> trace_sha256 of 3000 ticks, as measured when normal draws became portable
    ("clean", "evolve", 1): "b13bfa41ef5e3912be30b1e41fa4c785277504ae6b721a628756266f9bcffd90",
    ("two-zones-adjacent", "evolve", 2): "700874f04629d5350c643e1b34585f305cdf6ae52b9fdcfe88601f045cb286f7",
    ("clean", "random", 3): "72f78cc76f7eb65e9fc75b8effbb4aabddb9bcc6949d589e079bec14f7c38c46",
}


def test_a_seed_gives_the_same_trace_on_every_machine():
    """These hashes were measured on one machine; every other must give them too (docs/algorithm.md,
    "Arithmetic"): a CI on another CPU, C library or numpy build that fails here gives users other runs for
    the same seed. An intended change of the algorithm changes them, and says so in its commit."""
    from swarm.conformance import dirt_trace
    from swarm.stats import trace_sha256
    from worldsim.scenario import load_scenario

    got = {(name, policy, seed): trace_sha256(dirt_trace(load_scenario(name), BrainParams(policy=policy), seed, 3000))
           for name, policy, seed in PINNED}
    assert got == PINNED
