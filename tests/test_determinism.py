from swarm.conformance import check_seed_determinism
from swarm.params import BrainParams


def test_same_seed_same_trace_another_seed_another(clean):
    a = check_seed_determinism(clean, BrainParams(), seed=1, steps=400)
    b = check_seed_determinism(clean, BrainParams(), seed=2, steps=400)
    assert a != b


def test_random_policy_is_deterministic_too(clean):
    check_seed_determinism(clean, BrainParams(policy="random"), seed=3, steps=400)
