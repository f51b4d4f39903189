"""The genetic operators: bipolar crossover, mutation and the affinity coefficient."""

from __future__ import annotations

import numpy as np

from swarm.genome import Genomes
from worldsim.portable_math import normal, uniform


def affinity(a: np.ndarray, b: np.ndarray, genomes: Genomes) -> float:
    """1 - mean_i |a_i - b_i| / range_i: 1 for identical genomes, 0 for opposite corners."""
    return float(1.0 - np.mean(np.abs(a - b) / genomes.span))


def bipolar_crossover(
    better: np.ndarray,
    worse: np.ndarray,
    rng: np.random.Generator,
    genomes: Genomes,
    bias: float = 0.6,
    spread: float = 0.2,
) -> np.ndarray:
    """Each child gene sits near one parent's value, the pole chosen per gene (the better parent
    with probability `bias`). The offset from the pole is at most `spread` times the parents'
    distance, spread < 0.5, so a gene is never blended toward the parents' mean."""
    take_better = rng.random(better.size) < bias
    pole = np.where(take_better, better, worse)
    gap = np.abs(better - worse)
    child = pole + spread * gap * uniform(rng, -1.0, 1.0, size=better.size)
    return genomes.clip(child)


def mutate(g: np.ndarray, rng: np.random.Generator, genomes: Genomes, rate: float, sigma: float) -> np.ndarray:
    """Each gene, with probability `rate`, moves by a normal step of `sigma` times its range."""
    hit = rng.random(g.size) < rate
    step = normal(rng, sigma, g.size) * genomes.span
    return genomes.clip(np.where(hit, g + step, g))
