import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.genome import GenomeLayout, Genomes
from swarm.operators import affinity, bipolar_crossover, mutate

G = Genomes(GenomeLayout())


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_bipolar_crossover_never_blends_toward_the_mean(seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = G.random(rng), G.random(rng)
    child = bipolar_crossover(a, b, rng, G, bias=0.6, spread=0.2)
    gap = np.abs(a - b)
    nearest = np.minimum(np.abs(child - a), np.abs(child - b))
    to_mid = np.abs(child - 0.5 * (a + b))
    assert np.all(nearest <= 0.2 * gap + 1e-12)
    assert np.all(to_mid >= 0.3 * gap - 1e-12)  # the band around the mean stays empty
    assert np.all((child >= G.lo) & (child <= G.hi))


def test_bipolar_crossover_favours_the_better_parent_per_gene() -> None:
    rng = np.random.default_rng(1)
    a, b = G.lo.copy(), G.hi.copy()
    near_a = [np.mean(np.abs(bipolar_crossover(a, b, rng, G, 0.6, 0.2) - a) < np.abs(b - a) / 2) for _ in range(200)]
    assert 0.55 < np.mean(near_a) < 0.65


def test_affinity_is_one_for_identical_genomes_and_in_unit_interval() -> None:
    rng = np.random.default_rng(2)
    for _ in range(100):
        a, b = G.random(rng), G.random(rng)
        assert affinity(a, a, G) == 1.0
        assert 0.0 <= affinity(a, b, G) <= 1.0
        assert affinity(a, b, G) == affinity(b, a, G)
    assert affinity(G.lo, G.hi, G) == 0.0


def test_mutation_changes_about_rate_of_genes_and_stays_in_bounds() -> None:
    rng = np.random.default_rng(3)
    g = G.random(rng)
    changed = [np.mean(mutate(g, rng, G, 0.1, 0.1) != g) for _ in range(300)]
    assert 0.08 < np.mean(changed) < 0.12
    extreme = mutate(G.hi.copy(), rng, G, 1.0, 5.0)
    assert np.all((extreme >= G.lo) & (extreme <= G.hi))


def test_decoding_reads_memory_tool_and_affinity_genes() -> None:
    g = G.random(np.random.default_rng(4))
    sl = G.sl
    g[sl["memory"]], g[sl["tool"]], g[sl["affinity"]] = 7.4, 0.7, 2.5
    assert G.memory(g) == 7 and G.tool(g) == 2 and G.affinity_exponent(g) == 2.5
    g[sl["tool"]] = 0.2
    assert G.tool(g) == 1
