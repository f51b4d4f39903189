"""The embedded engine's per-tick brain arithmetic for a bank of robots, compiled (numba): the same
operations in the same order as a robot process's Python floats (`rbf_turn_one`, `advance_one`), so
the two engines give the same bits. Imported only by a bank of more than one robot: a robot process
never loads numba (about 55 MB more of resident memory)."""

from __future__ import annotations

import numpy as np

from worldsim.kernels import CACHE, exp, njit, sincos, tanh


@njit(cache=CACHE)
def rbf_turns(x, centres, scale_sq, neg_inv_width, weights, bias, omega_max, out):
    """out[i] = omega_max * tanh(sum_k w_ik exp(-inv_width_ik sum_d s_d (x_id - c_ikd)^2) + bias_i), both sums
    left to right as in `rbf_turn_one`. x: (n, D); centres: (n, K, D); scale_sq: (D,); the rest (n, K), (n,)."""
    n, k, d = centres.shape
    for i in range(n):
        total = 0.0
        for j in range(k):
            diff = x[i, 0] - centres[i, j, 0]
            acc = diff * diff * scale_sq[0]
            for m in range(1, d):
                diff = x[i, m] - centres[i, j, m]
                acc += diff * diff * scale_sq[m]
            phi = exp(acc * neg_inv_width[i, j])
            if j == 0:
                total = phi * weights[i, 0]
            else:
                total += phi * weights[i, j]
        out[i] = omega_max * tanh(total + bias[i])
    return out


@njit(cache=CACHE)
def sincos_of(angles, sin_out, cos_out):
    for i in range(angles.shape[0]):
        sin_out[i], cos_out[i] = sincos(angles[i])


def _raise_the_stop(exc: SystemError) -> None:
    """A Ctrl-C (or a stop signal turned into one, swarm.stop_signals) that comes while a kernel runs may be
    raised in the Python call the compiled code makes back (numba's unpickling of a constant); numba then
    raises SystemError "returned a result with an exception set", caused by it, and `swarm sim` ended in a
    traceback with status 1 instead of its one line and 130. The stop itself, if it is one; any other
    SystemError goes on as it came, with its cause (`raise ... from None` would have dropped it)."""
    if isinstance(exc.__cause__, KeyboardInterrupt):
        raise exc.__cause__ from None


def turns(x: np.ndarray, centres: np.ndarray, scale_sq: np.ndarray, neg_inv_width: np.ndarray,
          weights: np.ndarray, bias: np.ndarray, omega_max: float) -> np.ndarray:
    try:
        return rbf_turns(np.ascontiguousarray(x, dtype=np.float64), centres, scale_sq, neg_inv_width, weights, bias,
                         float(omega_max), np.empty(centres.shape[0]))
    except SystemError as exc:
        _raise_the_stop(exc)
        raise


def sincos_into(angles: np.ndarray, sin_out: np.ndarray, cos_out: np.ndarray) -> None:
    try:
        sincos_of(angles, sin_out, cos_out)
    except SystemError as exc:
        _raise_the_stop(exc)
        raise
