"""The RBF network controller, for a batch of robots at once or for one robot on Python floats.

turn = omega_max * tanh(sum_k w_k * exp(-inv_width_k * |s * (x - c_k)|^2) + bias)

The inputs x arrive in their raw units; `s` (one scale per input) puts them on [0, 1]. The
genome holds centres on that normalised scale, and `decode_centres` moves them to raw units once
per birth, so the hot path needs no per-input normalisation.

`rbf_turn` (a batch: the embedded engine) and `rbf_turn_one` (one robot on floats: a robot
process) give bit-identical turns, which is what makes a distributed run's trace equal to the
embedded engine's; a test checks it. The arithmetic is IEEE in both. Both sums run strictly left
to right: the batch sums along a slow axis, which numpy does row by row (along the fast axis it
sums pairwise). Every transcendental is the same numpy ufunc in both, whose result for an element
does not depend on the array around it. The one-robot path does its arithmetic on Python floats
because a robot process steps one robot a tick: there, a dozen numpy calls on one-row arrays cost
more than the arithmetic (in place, 49-54 against 61-69 us of CPU a tick for the whole brain step).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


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
    n, k, d = centres.shape
    # laid out (D, K, n), so both sums run over the first axis: numpy adds along a slow axis one row
    # at a time, in order (pairwise summation is only for the fast axis)
    diff = np.empty((d, k, n))
    np.subtract(x.T[:, None, :], centres.transpose(2, 1, 0), out=diff)
    diff *= diff
    diff *= scale_sq[:, None, None]
    phi = np.exp(np.add.reduce(diff, axis=0) * neg_inv_width.T)
    phi *= weights.T
    return omega_max * np.tanh(np.add.reduce(phi, axis=0) + bias)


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
    exponents = []
    for c, niw in zip(centres, neg_inv_width, strict=True):
        pairs = zip(x, c, scale_sq, strict=True)
        xi, ci, si = next(pairs)
        d = xi - ci
        acc = d * d * si
        for xi, ci, si in pairs:
            d = xi - ci
            acc += d * d * si
        exponents.append(acc * niw)
    phi = np.exp(exponents).tolist()
    total = phi[0] * weights[0]
    for k in range(1, len(phi)):
        total += phi[k] * weights[k]
    return omega_max * float(np.tanh(total + bias))
