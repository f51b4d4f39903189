from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm.brain import Body, Brains
from swarm.conformance import check_bank_equivalence
from swarm.params import BrainParams
from worldsim.scenario import load_scenario

BODY = Body(width=44.0, height=36.0, omega_max=np.pi / 4, d_max=100.0)


def frame(n: int, reward: float = 0.0, tick: int = 0) -> dict:
    z = np.zeros(n)
    return dict(tick=tick, x=np.full(n, 10.5), y=np.full(n, 10.5), heading=z, quadrants=np.zeros((n, 4)),
                dirt_here=z, collision=np.zeros(n, bool), zone=np.zeros(n, dtype=np.int64),
                reward=np.full(n, reward))


def mature_bank(params: BrainParams | None = None, n: int = 2, reward: float = 10.0) -> Brains:
    b = Brains(list(range(n)), params or BrainParams(), BODY, seed=9)
    for t in range(b.params.maturity_age):
        b.advance(**frame(n, reward, t))
    assert all(b.public_utility(k) is not None for k in range(n))
    return b


def test_the_embryo_is_replaced_only_by_a_better_candidate() -> None:
    b = mature_bank(BrainParams(affinity=False))
    embryo = b.embryo[0].copy()
    b.pre_utility[0] = 50.0
    genome, utility, name = b.public(1)
    assert not b.judge(0, genome, 40.0, name)  # mean (10 + 40) / 2 = 25 < 50
    assert np.array_equal(b.embryo[0], embryo)
    assert b.judge(0, genome, 100.0, name)  # mean 55 > 50
    assert not np.array_equal(b.embryo[0], embryo)
    assert b.pre_utility[0] == pytest.approx(55.0)
    assert b.embryo_parents[0] == (b.individual_name(0), name)


def test_affinity_scales_the_candidate_by_similarity_to_the_power_k() -> None:
    b = mature_bank(BrainParams(affinity=True))
    b.affinity_k[0] = 3.0
    peer = b.genomes.random(np.random.default_rng(0))
    b.judge(0, peer, 10.0, "x")
    a = 1.0 - np.mean(np.abs(b.genome[0] - peer) / b.genomes.span)
    assert b.pre_utility[0] == pytest.approx(10.0 * a**3)


def test_immature_robots_are_never_judged_and_judge_only_when_allowed() -> None:
    strict = Brains([0, 1], BrainParams(immature_judges=False), BODY, seed=9)
    strict.advance(**frame(2, 10.0))
    assert strict.public_utility(0) is None
    assert not strict.judge(0, strict.genome[1], 100.0, "r1.0")
    m = mature_bank()
    assert not m.judge(0, m.genome[1], None, "r1.0")  # an immature peer is never taken


def test_an_immature_robot_judges_with_its_own_utility_counted_as_zero() -> None:
    b = Brains([0, 1], BrainParams(affinity=False), BODY, seed=9)
    b.advance(**frame(2, 10.0))
    assert b.judge(0, b.genome[1], 100.0, "r1.0")
    assert b.pre_utility[0] == pytest.approx(50.0)  # (0 + 100) / 2


def test_the_body_changes_only_at_death_and_gets_a_mutated_embryo() -> None:
    p = BrainParams(affinity=False, energy_initial=300.0, energy_cost=3.0)
    b = mature_bank(p, reward=3.0)  # gains exactly its cost: it lives on
    b.judge(0, b.genome[1], 1000.0, "r1.0")
    genome, embryo = b.genome[0].copy(), b.embryo[0].copy()
    b.advance(**frame(2, 3.0, 200))
    assert np.array_equal(b.genome[0], genome)
    b.energy[0] = 1.0  # the next step costs 3 with no reward: death by energy
    r = frame(2, 3.0, 201)
    r["reward"] = np.array([0.0, 3.0])
    b.advance(**r)
    assert np.array_equal(b.genome[0], embryo)
    assert b.age[0] == 0 and b.energy[0] == p.energy_initial and b.generation[0] == 1
    assert 0 < np.mean(b.embryo[0] != b.genome[0]) < 0.5  # a mutation of the new body
    assert b.births[-1].parents == ("r0.0", "r1.0")
    assert b.deaths == 1


def test_death_at_the_end_of_the_lifespan() -> None:
    b = Brains([0], BrainParams(), BODY, seed=1)
    life = int(b.lifespan[0])
    for t in range(life - 1):
        b.advance(**frame(1, 50.0, t))
    assert b.deaths == 0
    b.advance(**frame(1, 50.0, life))
    assert b.deaths == 1


def test_each_robot_has_its_own_stream_from_seed_and_index() -> None:
    a = Brains([0, 1, 2], BrainParams(), BODY, seed=4)
    b = Brains([2], BrainParams(), BODY, seed=4)
    c = Brains([2], BrainParams(), BODY, seed=5)
    assert np.array_equal(a.genome[2], b.genome[0])
    assert not np.array_equal(b.genome[0], c.genome[0])
    assert not np.array_equal(a.genome[0], a.genome[1])


def test_turns_stay_within_omega_max_and_tools_are_valid() -> None:
    b = Brains(list(range(20)), BrainParams(), BODY, seed=2)
    turn, tool = b.advance(**frame(20, 1.0))
    assert np.all(np.abs(turn) <= BODY.omega_max)
    assert set(tool.tolist()) <= {1, 2}


@pytest.mark.parametrize("scenario,policy", [("clean", "evolve"), ("clean", "random"),
                                             ("two-zones-adjacent", "evolve")])
def test_a_bank_of_robots_equals_each_robot_alone(scenario: str, policy: str) -> None:
    """The embedded engine's batch and the distributed runtime's one-robot scalar path agree bit for bit
    (over 1500 ticks: past the first deaths and births, so new genomes are decoded and compared too)."""
    sc = load_scenario(scenario)
    updates = check_bank_equivalence(sc, BrainParams(policy=policy), seed=11, steps=1500)
    if policy == "evolve":
        assert updates > 0


@pytest.mark.parametrize("policy", ["evolve", "random"])
def test_a_bank_rebuilt_from_its_saved_state_continues_bit_for_bit(tmp_path: Path, policy: str) -> None:
    """Persistence (a restarted robot resumes): save mid-run through a real file, load into a fresh bank
    built with another seed, and both banks give identical turns, genomes and lineage from then on."""
    from swarm.persist import StateSlots

    sc = load_scenario("clean")
    params = BrainParams(policy=policy)
    rng = np.random.default_rng(5)

    def frames(t: int) -> dict[str, Any]:
        return dict(tick=t, x=rng.uniform(1, 40, 1), y=rng.uniform(1, 30, 1), heading=rng.uniform(-3, 3, 1),
                    quadrants=rng.integers(0, 3, (1, 4)), dirt_here=rng.uniform(0, 90, 1),
                    collision=rng.random(1) < 0.2, zone=np.zeros(1, dtype=np.int64), reward=rng.uniform(0, 5, 1))

    a = Brains([4], params, Body.of(sc), seed=3)
    peer = Brains([9], params, Body.of(sc), seed=3)
    for t in range(900):
        if t % 7 == 0:
            a.judge(0, *peer.public(0))
        a.advance(**frames(t))
    StateSlots(tmp_path, "brain").save(a.state())
    b = Brains([4], params, Body.of(sc), seed=99)
    b.load_state(StateSlots(tmp_path, "brain").load())
    assert a.generation[0] == b.generation[0] and (policy == "random" or a.generation[0] > 0)
    for t in range(900, 1800):
        f = frames(t)
        if t % 7 == 0:
            g = peer.public(0)
            a.judge(0, *g)
            b.judge(0, *g)
        ta, _ = a.advance(**f)
        tb, _ = b.advance(**f)
        assert ta[0] == tb[0], f"tick {t}"
    assert np.array_equal(a.genome, b.genome) and np.array_equal(a.embryo, b.embryo)
    def lineage(bank: Brains) -> list[tuple[int, int, tuple[str, str]]]:
        return [(x.tick, x.generation, x.parents) for x in bank.births]

    assert lineage(a) == lineage(b)


def test_a_save_keeps_its_lineage_as_bytes_and_a_save_of_the_version_before_still_loads() -> None:
    """The lineage grows with the run: saved as UTF-8 bytes, not in the JSON string of "meta" (a
    numpy string of 4 bytes a character), and an earlier version's save, with it in "meta", loads."""
    import json

    sc = load_scenario("clean")
    a = Brains([4], BrainParams(max_age=60), Body.of(sc), seed=3)
    rng = np.random.default_rng(5)
    for t in range(600):
        a.advance(tick=t, x=rng.uniform(1, 40, 1), y=rng.uniform(1, 30, 1), heading=rng.uniform(-3, 3, 1),
                  quadrants=rng.integers(0, 3, (1, 4)), dirt_here=rng.uniform(0, 90, 1), collision=rng.random(1) < 0.2,
                  zone=np.zeros(1, dtype=np.int64), reward=rng.uniform(0, 5, 1))
    assert len(a.births) >= 5
    state = a.state()
    births = [[b.tick, b.robot, b.generation, *b.parents] for b in a.births]
    assert state["births"].dtype == np.uint8 and state["births"].nbytes == len(json.dumps(births))
    assert "births" not in json.loads(str(state["meta"]))

    before = {k: v for k, v in state.items() if k != "births"}
    before["meta"] = np.array(json.dumps({**json.loads(str(state["meta"])), "births": births}))
    for saved in (state, before):
        b = Brains([4], BrainParams(max_age=60), Body.of(sc), seed=99)
        b.load_state(saved)
        assert b.births == a.births


def test_loading_another_robots_state_is_refused() -> None:
    sc = load_scenario("clean")
    a = Brains([1], BrainParams(), Body.of(sc), seed=1)
    with pytest.raises(ValueError, match="robots"):
        Brains([2], BrainParams(), Body.of(sc), seed=1).load_state(a.state())


@pytest.mark.parametrize("n", [1, 7, 20])
def test_the_one_robot_controller_on_floats_equals_the_batch_bit_for_bit(n: int) -> None:
    """rbf_turn_one (a robot process) and rbf_turn (the embedded engine's batch) over wide random
    controllers and inputs, every row, for batches of several sizes: not one bit may differ."""
    from swarm.controller import rbf_turn, rbf_turn_one

    rng = np.random.default_rng(n)
    for trial in range(50):
        k, d = (6, 13, 40)[trial % 3], 12  # 13 and 40: past the length where numpy starts summing pairwise
        x = rng.normal(0, 20, (n, d))
        centres = rng.normal(0, 20, (n, k, d))
        scale_sq = rng.uniform(0, 2, d) ** 2
        neg_inv_width = -np.exp(rng.normal(-3, 2, (n, k)))
        weights, bias = rng.normal(0, 2, (n, k)), rng.normal(0, 1, n)
        batch = rbf_turn(x, centres, scale_sq, neg_inv_width, weights, bias, 0.7)
        for i in range(n):
            one = rbf_turn_one(x[i].tolist(), centres[i].tolist(), scale_sq.tolist(), neg_inv_width[i].tolist(),
                               weights[i].tolist(), float(bias[i]), 0.7)
            assert one == batch[i], (i, one, batch[i])


def test_a_candidate_that_only_ties_the_pre_utility_does_not_replace_the_embryo() -> None:
    """The paper: the embryo is replaced when the parents' mean is higher than its pre-utility, not equal."""
    b = mature_bank(BrainParams(affinity=False))
    own = b.public_utility(0)
    b.pre_utility[0] = 0.5 * (own + 30.0)
    embryo = b.embryo[0].copy()
    assert not b.judge(0, b.genome[1], 30.0, "r1.0")
    assert np.array_equal(b.embryo[0], embryo)


def test_the_crossover_favours_the_better_parent() -> None:
    """Bipolar crossover takes each gene near the better parent with probability crossover_bias."""
    p = BrainParams(affinity=False, crossover_bias=1.0, crossover_spread=0.0)  # always the better pole, exactly
    b = mature_bank(p)
    own = b.public_utility(0)
    peer = b.genomes.random(np.random.default_rng(5))
    assert b.judge(0, peer, own + 100.0, "better")  # the peer is the better parent
    np.testing.assert_array_equal(b.embryo[0], peer)
    b.pre_utility[0] = 0.0
    worse = b.genomes.random(np.random.default_rng(6))
    assert b.judge(0, worse, own * 0.5, "worse")  # now robot 0 itself is the better parent
    np.testing.assert_array_equal(b.embryo[0], b.genome[0])


def test_a_birth_resets_the_embryos_pre_utility_and_parents() -> None:
    """After a death the new embryo is the new body's own mutation: pre-utility 0 (the first good mating
    of the new life replaces it) and both parents the new individual."""
    p = BrainParams(affinity=False)
    b = mature_bank(p, reward=3.0)
    b.judge(0, b.genome[1], 1000.0, "r1.0")
    assert b.pre_utility[0] > 0
    b.energy[0] = 1.0
    r = frame(2, 3.0, 201)
    r["reward"] = np.array([0.0, 3.0])
    b.advance(**r)
    assert b.generation[0] == 1 and b.pre_utility[0] == 0.0
    assert b.embryo_parents[0] == ("r0.1", "r0.1")


def step(b: Brains, path: str, tick: int, reward: float) -> float:
    """One tick of a one-robot bank through the batch `advance` ("bank") or the scalar `advance_one` ("one")."""
    if path == "bank":
        turn, _ = b.advance(**frame(1, reward, tick))
        return float(turn[0])
    turn, _ = b.advance_one(tick, 10.5, 10.5, 0.0, (0.0, 0.0, 0.0, 0.0), 0.0, False, 0, reward)
    return turn


PATHS = pytest.mark.parametrize("path", ["bank", "one"])


@PATHS
def test_energy_is_capped_at_energy_max(path: str) -> None:
    b = Brains([0], BrainParams(), BODY, seed=9)
    for t in range(3):
        step(b, path, t, 10_000.0)
        assert b.energy[0] == b.params.energy_max
    assert b.deaths == 0


@PATHS
def test_a_robot_left_with_exactly_zero_energy_dies(path: str) -> None:
    b = Brains([0], BrainParams(energy_cost=3.0), BODY, seed=9)
    b.energy[0] = 3.5
    step(b, path, 0, 0.0)  # 0.5 left: alive
    assert b.deaths == 0 and b.energy[0] == 0.5
    b.energy[0] = 3.0
    step(b, path, 1, 0.0)  # 3 - 3 = 0 exactly: dead, reborn with energy_initial
    assert b.deaths == 1 and b.generation[0] == 1 and b.energy[0] == b.params.energy_initial


@PATHS
def test_a_birth_clears_cleaned_dirt_and_the_memory_history(path: str) -> None:
    b = Brains([0], BrainParams(energy_cost=3.0), BODY, seed=9)
    for t in range(50):
        step(b, path, t, 3.0)  # gains its cost: lives on, with 150 cleaned and a full history
    assert b.cleaned[0] == 150.0 and b.hist_len[0] == b.params.memory_max + 1
    b.energy[0] = 1.0
    step(b, path, 50, 0.0)
    assert b.deaths == 1
    assert b.cleaned[0] == 0.0 and b.age[0] == 0
    assert b.hist_len[0] == 1  # cleared at the birth, then this tick's position


def test_lifespans_never_fall_below_maturity_plus_one() -> None:
    """max_age 120 with jitter 0.25 draws 90..150: the draws under 101 are raised to maturity_age + 1."""
    p = BrainParams(max_age=120, lifespan_jitter=0.25, maturity_age=100)
    life = Brains(list(range(200)), p, BODY, seed=3).lifespan
    assert life.min() == 101 and life.max() <= 150
    assert 0.1 < np.mean(life == 101) < 0.4  # the floor is reached (draws of 90..101 are about 18%)


def test_a_random_policy_robot_never_takes_an_embryo() -> None:
    b = Brains([0, 1], BrainParams(policy="random"), BODY, seed=9)
    for t in range(b.params.maturity_age):
        b.advance(**frame(2, 10.0, t))
    embryo, pre = b.embryo[0].copy(), b.pre_utility[0]
    genome, utility, name = b.public(1)
    assert not b.judge(0, genome, 1000.0, name)
    assert np.array_equal(b.embryo[0], embryo) and b.pre_utility[0] == pre
    assert b.judgements == 0 and b.embryo_updates == 0 and b.embryo_parents[0] == ("r0.0", "r0.0")


def test_judgements_count_each_judged_meeting_taken_or_not() -> None:
    b = mature_bank(BrainParams(affinity=False))
    genome, _, name = b.public(1)
    assert not b.judge(0, genome, None, name)  # an immature peer is not judged
    assert b.judgements == 0
    assert b.judge(0, genome, 1000.0, name)  # taken
    assert not b.judge(0, genome, 0.0, name)  # judged, not taken
    assert not b.judge(0, genome, 0.0, name)
    assert b.judgements == 3 and b.embryo_updates == 1


@PATHS
def test_random_policy_turns_have_both_signs_within_omega_max(path: str) -> None:
    b = Brains([0], BrainParams(policy="random"), BODY, seed=9)
    turns = np.array([step(b, path, t, 0.0) for t in range(600)])  # past two refills of the buffer
    assert np.all(np.abs(turns) <= BODY.omega_max)
    assert turns.min() < -0.9 * BODY.omega_max and turns.max() > 0.9 * BODY.omega_max
    assert 0.4 < np.mean(turns < 0) < 0.6


def saved_and_fresh() -> tuple[dict[str, np.ndarray], Brains]:
    a = Brains([0], BrainParams(), BODY, seed=3)
    for t in range(300):
        a.advance(**frame(1, 2.0, t))
    return a.state(), Brains([0], BrainParams(), BODY, seed=4)


def assert_same_state(x: dict[str, np.ndarray], y: dict[str, np.ndarray]) -> None:
    assert x.keys() == y.keys()
    for key in x:
        assert np.array_equal(x[key], y[key]), key


def test_load_state_refuses_an_age_of_another_dtype_and_changes_nothing() -> None:
    state, b = saved_and_fresh()
    before = b.state()
    bad = {**state, "age": state["age"].astype(np.float64)}
    with pytest.raises(ValueError, match="age"):
        b.load_state(bad)
    assert_same_state(b.state(), before)


def test_load_state_refuses_a_corrupted_random_stream_and_changes_nothing() -> None:
    import json

    state, b = saved_and_fresh()
    before = b.state()
    meta = json.loads(str(state["meta"]))
    meta["rngs"][0]["bit_generator"] = "MT19937"
    with pytest.raises(ValueError, match="PCG64"):
        b.load_state({**state, "meta": np.array(json.dumps(meta))})
    assert_same_state(b.state(), before)
    b.load_state(state)  # the same state, uncorrupted, loads
    assert not np.array_equal(b.genome, before["genome"])
