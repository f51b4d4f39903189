import numpy as np
import pytest

from swarm.genome import GenomeLayout, Genomes
from swarm.species import SPECIES_THRESHOLD, species_labels, species_sizes
from worldsim.scenario import TOOL_SWEEP, TOOL_VACUUM

G = Genomes(GenomeLayout())


def at(fraction: float) -> np.ndarray:
    """The genome at `fraction` of every gene's range: two of them are |f1 - f2| apart."""
    return G.lo + fraction * G.span


def cluster(fraction: float, size: int, rng: np.random.Generator) -> np.ndarray:
    """`size` genomes within 0.001 of each other (per gene, as a fraction of its range)."""
    return at(fraction) + rng.uniform(0, 0.001, (size, G.lo.size)) * G.span


def test_labels_rank_species_by_size_largest_first() -> None:
    rng = np.random.default_rng(1)
    pairs, fives, threes = cluster(0.1, 2, rng), cluster(0.4, 5, rng), cluster(0.7, 3, rng)
    labels = species_labels(np.concatenate([pairs, fives, threes]), G)  # listed neither by size nor reversed
    assert labels.tolist() == [2] * 2 + [0] * 5 + [1] * 3
    assert species_sizes(labels) == [5, 3, 2]


def test_a_chain_of_close_neighbours_is_one_species_single_linkage() -> None:
    a, b, c = at(0.3), at(0.4), at(0.5)  # a-b and b-c 0.1 apart, under the threshold; a-c 0.2, over it
    assert species_labels(np.stack([a, c]), G).tolist() == [0, 1]
    assert species_labels(np.stack([a, c, b]), G).tolist() == [0, 0, 0]  # linked through b, listed last


def test_the_default_threshold_is_0_15() -> None:
    assert SPECIES_THRESHOLD == 0.15
    assert species_labels(np.stack([at(0.2), at(0.349)]), G).tolist() == [0, 0]
    assert species_labels(np.stack([at(0.2), at(0.351)]), G).tolist() == [0, 1]


def test_distances_are_scaled_by_each_genes_range() -> None:
    """The memory gene spans 31: a gap of 20 in it alone is 20 / 31 / 88 = 0.007 apart (0.23 unscaled)."""
    a = at(0.5)
    b = a.copy()
    a[G.sl["memory"]], b[G.sl["memory"]] = 5.0, 25.0
    assert species_labels(np.stack([a, b]), G).tolist() == [0, 0]


def test_a_cluster_carrying_two_tools_is_two_species() -> None:
    pop = cluster(0.5, 5, np.random.default_rng(2))
    tools = np.array([TOOL_VACUUM, TOOL_SWEEP, TOOL_VACUUM, TOOL_SWEEP, TOOL_VACUUM])
    assert species_labels(pop, G).tolist() == [0] * 5
    assert species_labels(pop, G, tools=tools).tolist() == [0, 1, 0, 1, 0]  # 3 vacuum robots, then 2 sweep


def test_a_distance_exactly_at_the_threshold_does_not_link() -> None:
    """Linked means strictly under the threshold. The tool gene spans exactly 1, so a gap of 0.5 in it alone
    is a distance of 0.5 / 88 to the last bit; both paths are checked (row by row above 4e6 entries)."""
    a = at(0.5)
    b = a.copy()
    a[G.sl["tool"]], b[G.sl["tool"]] = 0.25, 0.75
    exact = 0.5 / G.lo.size
    assert species_labels(np.stack([a, b]), G, threshold=exact).tolist() == [0, 1]
    assert species_labels(np.stack([a, b]), G, threshold=np.nextafter(exact, 1.0)).tolist() == [0, 0]
    big = np.stack([a] * 120 + [b] * 100)  # 220 * 220 * 88 entries: the row-by-row path
    assert species_sizes(species_labels(big, G, threshold=exact)) == [120, 100]
    assert species_sizes(species_labels(big, G, threshold=np.nextafter(exact, 1.0))) == [220]


def test_tools_of_another_length_than_the_genomes_are_refused() -> None:
    pop = cluster(0.5, 5, np.random.default_rng(2))
    with pytest.raises(ValueError, match="4 tools for 5 genomes"):  # not labels that left the tools out unseen
        species_labels(pop, G, tools=np.full(4, TOOL_SWEEP))
