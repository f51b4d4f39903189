"""worldsim.portable_math: one answer on every machine, close to the true value, and the same bits from
its scalar, array and numba (world kernel) forms."""

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import pytest

from worldsim import kernels
from worldsim import portable_math as pm

RNG = np.random.default_rng(20261218)


def bits(values: npt.ArrayLike) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).view(np.int64)


def ulps(got: npt.ArrayLike, want: npt.ArrayLike) -> float:
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    return float(np.max(np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300))))


EDGES = [0.0, -0.0, 1e-300, -1e-300, 1e-9, -1e-9, pm.HALF_LN2, -pm.HALF_LN2, 0.3465, -0.3466, 1.0, -1.0, 22.0,
         22.0000001, -30.0, 700.0, 709.78, -708.4, -745.0, -745.3, -800.0, 800.0]
WIDE = np.concatenate([RNG.uniform(-1, 1, 4000), RNG.uniform(-50, 50, 4000), RNG.uniform(-745, 709, 4000), EDGES])


@pytest.mark.parametrize("name, reference, tolerance", [("exp", math.exp, 2), ("expm1", math.expm1, 8),
                                                     ("tanh", math.tanh, 8)])
def test_every_form_gives_the_same_bits_and_stays_within_a_few_ulps(name: str, reference: Callable[[float], float],
                                                                    tolerance: int) -> None:
    scalar = getattr(pm, name)
    one_by_one = [scalar(float(v)) for v in WIDE]
    if hasattr(pm, f"{name}_array"):  # the numpy form: the genome's decoding and the dirt table
        assert np.array_equal(bits(one_by_one), bits(getattr(pm, f"{name}_array")(WIDE))), name
    if hasattr(kernels, name):  # compiled: the embedded engine's controller
        assert np.array_equal(bits(one_by_one), bits([getattr(kernels, name)(float(v)) for v in WIDE])), name
    finite = [v for v in WIDE if v < 709.0]
    assert ulps([scalar(float(v)) for v in finite], [reference(float(v)) for v in finite]) <= tolerance


def test_sin_and_cos_agree_across_forms_and_with_the_c_library() -> None:
    x = np.concatenate([RNG.uniform(-8, 8, 20000), RNG.uniform(-1e4, 1e4, 2000), [0.0, -0.0, math.pi, -math.pi,
                                                                                   math.pi / 2, 1e-200]])
    one_by_one = np.array([pm.sincos(float(v)) for v in x])
    compiled = np.array([kernels.sincos(float(v)) for v in x])  # the world's kernels and the bank's
    assert np.array_equal(bits(one_by_one), bits(compiled))
    assert np.max(np.abs(one_by_one[:, 0] - np.sin(x))) < 4e-16 and np.max(np.abs(one_by_one[:, 1] - np.cos(x))) < 4e-16
    assert all(math.isnan(v) for v in (*pm.sincos(math.inf), *pm.sincos(math.nan), *kernels.sincos(math.nan)))


def test_log_and_power() -> None:
    x = pm.exp_array(RNG.uniform(-700, 700, 5000))
    assert ulps([pm.log(float(v)) for v in x], [math.log(float(v)) for v in x]) <= 2
    base, exponent = RNG.uniform(0, 1, 5000), RNG.uniform(0, 10, 5000)
    got = [pm.power(float(b), float(e)) for b, e in zip(base, exponent, strict=True)]
    want = [float(b) ** float(e) for b, e in zip(base, exponent, strict=True)]
    assert np.allclose(got, want, rtol=1e-13, atol=0)  # exp(e log b): |e log b| ulps of e log b, at most ~1e-14
    assert pm.power(0.0, 2.0) == 0.0 and pm.power(0.0, 0.0) == 1.0 and pm.power(0.4, 0.0) == 1.0
    assert pm.log(0.0) == -math.inf and math.isnan(pm.log(-1.0)) and pm.log(math.inf) == math.inf


def test_exact_points_and_special_values() -> None:
    assert pm.exp(0.0) == 1.0 and pm.log(1.0) == 0.0 and pm.sincos(0.0) == (0.0, 1.0)
    assert math.copysign(1.0, pm.tanh(-0.0)) == -1.0 and pm.tanh(30.0) == 1.0 and pm.tanh(-30.0) == -1.0
    assert pm.exp(-800.0) == 0.0 and pm.exp(800.0) == math.inf and math.isnan(pm.exp(math.nan))
    out = pm.exp_array(np.array([np.nan, -np.inf, np.inf, -800.0, 800.0]))
    assert np.isnan(out[0]) and list(out[1:]) == [0.0, np.inf, 0.0, np.inf]


def test_constants_come_from_the_true_ln2_and_pi_split_as_documented() -> None:
    assert float(pm._LN2) == math.log(2.0) and float(pm._PI) == math.pi
    for hi, lo, true, bits_hi in ((pm.LN2_HI, pm.LN2_LO, pm._LN2, 32), (pm.PIO2_HI, pm.PIO2_LO, pm._PI / 2, 33)):
        mantissa = math.frexp(hi)[0]
        assert math.ldexp(mantissa, bits_hi) == int(math.ldexp(mantissa, bits_hi))  # n * hi is exact for small n
        assert abs(float(true - pm.Fraction(hi) - pm.Fraction(lo))) < 1e-25


def test_normal_draws_are_normal_and_use_two_uniform_draws_a_pair() -> None:
    x = pm.normal(np.random.default_rng(5), 2.0, 200_001)
    assert x.size == 200_001 and abs(x.mean()) < 0.02 and abs(x.std() - 2.0) < 0.02  # SE of the mean: 0.0045
    assert abs((np.abs(x) > 4.0).mean() - 0.0455) < 0.003  # beyond 2 sigma, both tails: 4.55%
    rng = np.random.default_rng(7)
    pm.normal(rng, 1.0, 5)  # 3 pairs: 6 uniform draws, whatever they are (numpy's ziggurat takes a varying number)
    assert rng.random() == np.random.default_rng(7).random(7)[6]


def test_pinned_bits() -> None:
    """What this module answers, as hex: the same on every IEEE-754 machine. A CI on another CPU, libc or numpy
    build that differs here would give other traces for the same seed."""
    pins = {
        "exp(0.1)": (pm.exp(0.1), "0x1.1aec7b35a00d4p+0"),
        "exp(-3.7)": (pm.exp(-3.7), "0x1.9511fc6871044p-6"),
        "exp(20)": (pm.exp(20.0), "0x1.ceb088b68e804p+28"),
        "exp(-700)": (pm.exp(-700.0), "0x1.14f2b0fb9307fp-1010"),
        "tanh(0.01)": (pm.tanh(0.01), "0x1.47ab48ae4595ep-7"),
        "tanh(-0.3)": (pm.tanh(-0.3), "-0x1.2a4dda7d914f9p-2"),
        "tanh(2.5)": (pm.tanh(2.5), "0x1.f9258260a71c1p-1"),
        "sin(1)": (pm.sincos(1.0)[0], "0x1.aed548f090ceep-1"),
        "cos(1)": (pm.sincos(1.0)[1], "0x1.14a280fb5068cp-1"),
        "sin(-2.9)": (pm.sincos(-2.9)[0], "-0x1.e9fb8d64830e2p-3"),
        "cos(3.1415)": (pm.sincos(3.1415)[1], "-0x1.ffffffdb21094p-1"),
        "log(50)": (pm.log(50.0), "0x1.f4bd2b7ac1bafp+1"),
        "power(0.83, 4.2)": (pm.power(0.83, 4.2), "0x1.d4323e689bd1bp-2"),
        "normal, seed 5": (float(pm.normal(np.random.default_rng(5), 1.0, 1)[0]), "0x1.49a4336b4bdfap-1"),
    }
    assert {name: got.hex() for name, (got, _) in pins.items()} == {name: want for name, (_, want) in pins.items()}
