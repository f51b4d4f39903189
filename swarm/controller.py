"""The RBF network controller, for a batch of robots at once or for one robot on Python floats.

turn = omega_max * tanh(sum_k w_k * exp(-inv_width_k * |s * (x - c_k)|^2) + bias)

The inputs x arrive in their raw units; `s` (one scale per input) puts them on [0, 1]. The
genome holds centres on that normalised scale, and `decode_centres` moves them to raw units once
per birth, so the hot path needs no per-input normalisation.

`rbf_turn` (a batch: the embedded engine) and `rbf_turn_one` (one robot on floats: a robot
process) give bit-identical turns, which is what makes a distributed run's trace equal to the
embedded engine's; a test checks it. Both do the same IEEE operations in the same order, both sums
strictly left to right; exp and tanh are worldsim.portable_math's, which give the same bits on every
machine (numpy's own differ by CPU). The batch runs compiled (swarm.bank_kernels, numba); the one
robot on Python floats, since a robot process steps one robot a tick and never loads numba.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from worldsim.portable_math import exp, tanh


def decode_centres(norm_centres: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Centres on the normalised scale (x_norm = scale * x_raw + offset) to raw input units."""
    return (norm_centres - offset) / scale


def rbf_turn(
    x: np.ndarray,
    centres: np.ndarray,
    scale_sq: np.ndarray,
    neg_inv_width: np.ndarray,
    weights: np.ndarray,
    bias: np.ndarray,
    omega_max: float,
) -> np.ndarray:
    """x: (n, D) raw inputs; centres: (n, K, D) raw; scale_sq: (D,); neg_inv_width, weights: (n, K)."""
    from swarm.bank_kernels import turns  # numba: only a bank loads it, never a robot process

    return turns(x, centres, scale_sq, neg_inv_width, weights, bias, omega_max)


def rbf_turn_one(
    x: Sequence[float],
    centres: Sequence[Sequence[float]],
    scale_sq: Sequence[float],
    neg_inv_width: Sequence[float],
    weights: Sequence[float],
    bias: float,
    omega_max: float,
) -> float:
    """`rbf_turn` for one robot: the same operations in the same order, on Python floats."""
    phi = []
    for c, niw in zip(centres, neg_inv_width, strict=True):
        pairs = zip(x, c, scale_sq, strict=True)
        xi, ci, si = next(pairs)
        d = xi - ci
        acc = d * d * si
        for xi, ci, si in pairs:
            d = xi - ci
            acc += d * d * si
        phi.append(exp(acc * niw))
    total = phi[0] * weights[0]
    for k in range(1, len(phi)):
        total += phi[k] * weights[k]
    return omega_max * tanh(total + bias)
