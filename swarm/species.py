"""Species: clusters of genomes under the affinity's normalised distance.

Two genomes are linked when their distance (1 - affinity, the mean of |g_i - h_i| / range_i) is
below SPECIES_THRESHOLD; a species is a connected group (single linkage). Two random genomes sit
about 1/3 apart, a genome and its mutation about 0.01, so 0.15 separates lineages from strangers.
"""

from __future__ import annotations

import numpy as np

from swarm.genome import Genomes

SPECIES_THRESHOLD = 0.15


def _linked(pop: np.ndarray, genomes: Genomes, threshold: float) -> np.ndarray:
    scaled = pop / genomes.span
    n = len(pop)
    if n * n * pop.shape[1] <= 4_000_000:
        dist = np.abs(scaled[:, None, :] - scaled[None, :, :]).mean(axis=2)
        return dist < threshold
    # large swarms: row by row, so memory stays O(n * genes)
    out = np.empty((n, n), dtype=bool)
    for i in range(n):
        out[i] = np.abs(scaled - scaled[i]).mean(axis=1) < threshold
    return out


def species_labels(pop: np.ndarray, genomes: Genomes, threshold: float = SPECIES_THRESHOLD,
                   tools: np.ndarray | None = None) -> np.ndarray:
    """Label per genome, 0 for the largest species, 1 for the next, and so on. With `tools` (two-task
    worlds), robots of one genome cluster that carry different tools are different species: the
    tool is one gene, so it barely moves the distance, yet it decides what a robot can clean."""
    n = len(pop)
    if tools is not None and len(tools) != n:  # a caller's mistake: labels without the tools would pass unseen
        raise ValueError(f"{len(tools)} tools for {n} genomes")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    linked = _linked(pop, genomes, threshold)
    labels = np.full(n, -1, dtype=np.int64)
    current = 0
    for start in range(n):
        if labels[start] >= 0:
            continue
        frontier = [start]
        labels[start] = current
        while frontier:
            i = frontier.pop()
            for j in np.flatnonzero(linked[i] & (labels < 0)):
                labels[j] = current
                frontier.append(int(j))
        current += 1
    if tools is not None:
        _, labels = np.unique(np.stack([labels, np.asarray(tools)], axis=1), axis=0, return_inverse=True)
        labels = labels.reshape(-1)
    sizes = np.bincount(labels)
    order = np.argsort(-sizes, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return rank[labels]


def species_sizes(labels: np.ndarray) -> list[int]:
    return [int(c) for c in np.bincount(labels)] if labels.size else []
