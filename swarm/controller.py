"""The RBF network controller, evaluated for a batch of robots at once.

turn = omega_max * tanh(sum_k w_k * exp(-inv_width_k * |s * (x - c_k)|^2) + bias)

The inputs x arrive in their raw units; `s` (one scale per input) puts them on [0, 1]. The
genome holds centres on that normalised scale, and `decode_centres` moves them to raw units once
per birth, so the hot path needs no per-input normalisation.

Row i of the result depends only on row i of the inputs, computed by the same element-wise numpy
kernels whatever the batch size, so one robot alone (the distributed runtime) and twenty in a
batch (the embedded engine) give bit-identical turns; a test checks this.
"""

from __future__ import annotations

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
    diff = x[:, None, :] - centres
    diff *= diff
    diff *= scale_sq
    phi = np.exp(diff.sum(axis=2) * neg_inv_width)
    phi *= weights
    return omega_max * np.tanh(phi.sum(axis=1) + bias)
