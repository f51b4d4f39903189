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


def test_the_memory_gene_is_read_rounded_to_nearest() -> None:
    g = G.random(np.random.default_rng(4))
    for value, n in [(7.6, 8), (7.4, 7), (1.2, 1), (31.5, 32)]:
        g[G.sl["memory"]] = value
        assert G.memory(g) == n, value


def test_the_layout_ends_with_bias_memory_tool_and_affinity() -> None:
    """docs/algorithm.md: centres K*D, log inverse widths K, weights K, then bias, memory, tool, affinity."""
    for layout in (GenomeLayout(), GenomeLayout(centres=3, inputs=5)):
        n, k, d = layout.size, layout.centres, layout.inputs
        sl = layout.slices
        assert (sl["tool"], sl["affinity"]) == (slice(n - 2, n - 1), slice(n - 1, n))
        assert (sl["bias"], sl["memory"]) == (slice(n - 4, n - 3), slice(n - 3, n - 2))
        assert (sl["centres"], sl["log_inv_width"], sl["weights"]) == (
            slice(0, k * d), slice(k * d, k * d + k), slice(k * d + k, k * d + 2 * k))
    assert GenomeLayout().size == 88


def test_the_gene_bounds_are_the_documented_ranges() -> None:
    genomes = Genomes(GenomeLayout(memory_max=20))
    expected = {"centres": (-0.2, 1.2), "log_inv_width": (np.log(0.5), np.log(50.0)), "weights": (-3.0, 3.0),
                "bias": (-3.0, 3.0), "memory": (1.0, 20.0), "tool": (0.0, 1.0), "affinity": (0.0, 10.0)}
    for name, (lo, hi) in expected.items():
        sl = genomes.sl[name]
        np.testing.assert_allclose(genomes.lo[sl], lo, rtol=1e-15, err_msg=name)
        np.testing.assert_allclose(genomes.hi[sl], hi, rtol=1e-15, err_msg=name)


def test_the_width_gene_is_a_log_inverse_width_read_through_exp() -> None:
    g = G.random(np.random.default_rng(5))
    g[G.sl["log_inv_width"]] = np.log([0.5, 1.0, 2.0, 5.0, 20.0, 50.0])
    np.testing.assert_allclose(G.inv_width(g), [0.5, 1.0, 2.0, 5.0, 20.0, 50.0], rtol=1e-14)


def test_the_crossover_offset_from_the_pole_is_symmetric() -> None:
    """child = pole + spread * gap * U(-1, 1): over many seeds the offset averages 0 and fills both sides."""
    better, worse = G.lo + 0.5 * G.span, G.lo + 0.7 * G.span  # inside the range: no clipping
    gap = np.abs(better - worse)
    offsets = np.concatenate([
        (bipolar_crossover(better, worse, np.random.default_rng(seed), G, bias=1.0, spread=0.2) - better) / (0.2 * gap)
        for seed in range(200)])
    assert abs(offsets.mean()) < 0.03  # 17,600 draws: the mean's deviation is about 0.004
    assert offsets.min() < -0.99 and offsets.max() > 0.99 and np.all(np.abs(offsets) <= 1.0 + 1e-9)
    assert 0.48 < np.mean(offsets < 0) < 0.52


def test_a_mutation_step_is_sigma_times_each_genes_range() -> None:
    rng = np.random.default_rng(6)
    g = G.lo + 0.5 * G.span  # 50 sigma from either bound: no clipping
    steps = np.stack([(mutate(g, rng, G, 1.0, 0.01) - g) / G.span for _ in range(1000)])
    for name, sl in G.sl.items():  # the spans go from 1 (tool) to 31 (memory)
        assert 0.0093 < steps[:, sl].std() < 0.0107, name
