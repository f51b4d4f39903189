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


PINNED = {  # (scenario, policy, seed) -> trace_sha256 of 3000 ticks, as measured at commit 5346d63
    ("clean", "evolve", 1): "b2a7a803055dc4608020e85e9b87635dae73c8f8afd4e6b58f8719062218f956",
    ("two-zones-adjacent", "evolve", 2): "7bab3f796f53c7cf2465e4478f91ad24ae05fc65a9297ae8888b2d462886fc73",
    ("clean", "random", 3): "6839a52e5ebb8044c146ccceafcc6645219f9924b46b1f42de98834a9826249e",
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
