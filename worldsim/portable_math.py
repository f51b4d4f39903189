"""exp, expm1, tanh, log, power, sin and cos from IEEE-754 basic operations only: the same bits on
every machine.

numpy picks its transcendental loops by CPU at run time (SVML or its own SIMD code where AVX-512 is
found, the C library elsewhere), and the C library's differ by library and version. Each can be off
in the last bit from another, and an evolving swarm is chaotic: a last-bit difference in one
controller output becomes another run within a few thousand ticks. The same seed then gave another
trace on another machine. Here each function is a fixed sequence of +, -, *, / and exact scalings by
a power of two, which IEEE-754 rounds one way everywhere; the scalar and the array form of each do
the same operations in the same order, so a robot process (scalars) and the embedded engine (arrays)
agree to the bit. The world's kernels and the embedded engine's controller run these same functions
compiled by numba (worldsim.kernels), which keeps IEEE order and rounding: again the same bits.

Accuracy, against the C library: exp within 1 unit in the last place, tanh 3, log 2, expm1 8,
power about |exponent * log(base)| units (exp of a rounded product); sin and cos within 1 unit on
[-4, 4] but for their zeros, where the error is absolute, below 1e-22, as for |x| up to 1e5. None of
this needs correct rounding, only one answer. Constants come from decimal expansions of ln 2 and
pi, split as Cody and Waite do.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

_LN2 = Fraction("0.693147180559945309417232121458176568075500134360255254120680009")
_PI = Fraction("3.14159265358979323846264338327950288419716939937510582097494459")


def _split(value: Fraction, bits: int) -> tuple[float, float]:
    """(hi, lo): hi is `value` cut to `bits` significant bits, so n * hi is exact for small integers n,
    and lo the double nearest to the rest."""
    exponent = math.frexp(float(value))[1]
    hi = math.ldexp(math.floor(math.ldexp(float(value), bits - exponent)), exponent - bits)
    return hi, float(value - Fraction(hi))


LN2_HI, LN2_LO = _split(_LN2, 32)
INV_LN2 = float(1 / _LN2)
HALF_LN2 = float(_LN2 / 2)
PIO2_HI, PIO2_LO = _split(_PI / 2, 33)
TWO_OVER_PI = float(2 / _PI)
SQRT_HALF = math.sqrt(0.5)  # sqrt is correctly rounded by IEEE-754: the same everywhere
EXP_OVERFLOW = 709.782712893384  # above it exp overflows to inf
EXP_UNDERFLOW = -745.2  # below it exp rounds to 0

# Taylor coefficients 1/k!, each one correctly rounded division of exact integers
_F = [1.0 / math.factorial(k) for k in range(18)]
F1, F2, F3, F4, F5, F6, F7, F8, F9, F10, F11, F12, F13 = _F[1:14]
S3, S5, S7, S9, S11, S13, S15, S17 = (-_F[3], _F[5], -_F[7], _F[9], -_F[11], _F[13], -_F[15], _F[17])
C2, C4, C6, C8, C10, C12, C14, C16 = (-_F[2], _F[4], -_F[6], _F[8], -_F[10], _F[12], -_F[14], _F[16])
# log(m) = 2 atanh(s) = 2 (s + s^3/3 + s^5/5 + ...), s = (m - 1)/(m + 1), |s| <= 0.172
L3, L5, L7, L9, L11, L13, L15, L17, L19, L21 = (1.0 / k for k in range(3, 22, 2))


def _expm1_poly(x):
    """exp(x) - 1 for |x| <= ln2/2, on a float or an array (Horner), with no cancellation: degree 13, error
    below 1e-17 relative."""
    p = F13 * x + F12
    p = p * x + F11
    p = p * x + F10
    p = p * x + F9
    p = p * x + F8
    p = p * x + F7
    p = p * x + F6
    p = p * x + F5
    p = p * x + F4
    p = p * x + F3
    p = p * x + F2
    p = p * x + F1
    return p * x


def _exp_poly(r):
    """exp(r) for |r| <= ln2/2: the same polynomial with its constant term, added last (as Horner's last step)."""
    return _expm1_poly(r) + 1.0


def _sin_poly(r):
    r2 = r * r
    return r + r * r2 * (S3 + r2 * (S5 + r2 * (S7 + r2 * (S9 + r2 * (S11 + r2 * (S13 + r2 * (S15 + r2 * S17)))))))


def _cos_poly(r):
    r2 = r * r
    return 1.0 + r2 * (C2 + r2 * (C4 + r2 * (C6 + r2 * (C8 + r2 * (C10 + r2 * (C12 + r2 * (C14 + r2 * C16)))))))


# ----------------------------------------------------------------- scalars (a robot's per-frame path)
def exp(x: float) -> float:
    if not x < EXP_OVERFLOW:
        return x if x != x else math.inf
    if x < EXP_UNDERFLOW:
        return 0.0
    n = math.floor(x * INV_LN2 + 0.5)
    return math.ldexp(_exp_poly((x - n * LN2_HI) - n * LN2_LO), n)


def expm1(x: float) -> float:
    return _expm1_poly(x) if -HALF_LN2 < x < HALF_LN2 else exp(x) - 1.0


def tanh(x: float) -> float:
    t = abs(x)
    if t > 22.0:  # 1 - tanh(22) is below half an ulp of 1
        return math.copysign(1.0, x)
    em = expm1(-2.0 * t)
    return math.copysign(-em / (2.0 + em), x)


def log(x: float) -> float:
    if not x > 0.0 or x == math.inf:
        return math.nan if x != x or x < 0.0 else (-math.inf if x == 0.0 else x)
    m, e = math.frexp(x)  # x = m * 2**e, m in [0.5, 1): both exact
    if m < SQRT_HALF:
        m, e = m * 2.0, e - 1
    f = m - 1.0
    s = f / (2.0 + f)
    s2 = s * s
    tail = s2 * (L3 + s2 * (L5 + s2 * (L7 + s2 * (L9 + s2 * (L11 + s2 * (L13 + s2 * (L15 + s2 * (L17 + s2 * (
        L19 + s2 * L21)))))))))
    return e * LN2_HI + (2.0 * s + (2.0 * s * tail + e * LN2_LO))


def power(base: float, exponent: float) -> float:
    """base ** exponent for base >= 0 (an affinity in [0, 1] to its evolved exponent)."""
    if exponent == 0.0:
        return 1.0
    if base == 0.0:
        return 0.0 if exponent > 0.0 else math.inf
    return exp(exponent * log(base))


def sincos(x: float) -> tuple[float, float]:
    """(sin x, cos x): x less its nearest multiple of pi/2, then one polynomial each."""
    if x - x != 0.0:  # inf or NaN
        return math.nan, math.nan
    n = math.floor(x * TWO_OVER_PI + 0.5)
    r = (x - n * PIO2_HI) - n * PIO2_LO
    s, c = _sin_poly(r), _cos_poly(r)
    q = n % 4
    if q == 0:
        return s, c
    if q == 1:
        return c, -s
    if q == 2:
        return -s, -c
    return -c, s


def uniform(rng: np.random.Generator, low, high, size=None):
    """`rng.uniform(low, high, size)` from the same stream, as low + (high - low) * u with each operation rounded
    on its own: numpy's ARM64 and ppc64le builds let the compiler fuse its multiply and add into one FMA, which
    rounds once (numpy issue 22993), and their draws then differ in the last bit from an x86-64 machine's."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    u = rng.random(np.broadcast_shapes(low.shape, high.shape) if size is None else size)
    return low + (high - low) * u


TWO_PI = 2.0 * math.pi  # exact: a doubling


def normal(rng: np.random.Generator, scale: float, size: int) -> np.ndarray:
    """`size` draws of a normal of mean 0 and standard deviation `scale`, by Box and Muller's transform of pairs
    of `rng.random` draws: numpy's own ziggurat takes the value of its tail draws (about 1 in 4000) from the C
    library's log1p. A birth's mutation makes 88; this costs about 3 us a pair."""
    pairs = (size + 1) // 2
    u = rng.random(2 * pairs).tolist()
    out: list[float] = []
    for i in range(0, 2 * pairs, 2):
        radius = math.sqrt(-2.0 * log(1.0 - u[i]))  # 1 - u in (0, 1]: the log is finite
        s, c = sincos(TWO_PI * u[i + 1])
        out += (radius * c, radius * s)
    return scale * np.array(out[:size])


# ----------------------------------------------------------------- arrays (the embedded engine's banks)
def exp_array(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        xc = np.clip(x, EXP_UNDERFLOW - 1.0, EXP_OVERFLOW + 1.0)
        n = np.floor(xc * INV_LN2 + 0.5)
        # int32: ldexp takes a C int (or long, 32 bits on Windows); |n| stays below 1600 after the clip
        out = np.ldexp(_exp_poly((xc - n * LN2_HI) - n * LN2_LO), np.nan_to_num(n).astype(np.int32))
        out = np.where(x < EXP_UNDERFLOW, 0.0, out)
        return np.where(x < EXP_OVERFLOW, out, np.where(np.isnan(x), x, np.inf))


def expm1_array(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    small = (x > -HALF_LN2) & (x < HALF_LN2)
    return np.where(small, _expm1_poly(x), exp_array(x) - 1.0)
