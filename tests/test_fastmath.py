"""The fast Lacroute correction (mi_opacorr.fastmath: square roots at N = 2, 4, 8, else the
polynomials) against float64 numpy."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import lanes

from mi_opacorr import corrections as C
from mi_opacorr import fastmath as F

#: Relative error of a' against float64 (measured worst 3.3e-7 over every float32 opacity with
#: a normal result for the polynomials, 1.1e-7 / 2.0e-7 / 2.8e-7 for the square roots at
#: N = 2 / 4 / 8; the log1p/expm1 form: 2.3e-7). About 6 float32 ulps.
RTOL = 5e-7

#: Smallest normal float32: the JIT flushes denormal results to zero.
FLOAT32_TINY = float(np.finfo(np.float32).tiny)

OVERSAMPLINGS = [2, 3, 5, 8, 10, 16, 64]


def float32_opacities() -> np.ndarray:
    """A dense grid of [0, 1], tiny opacities down to 1e-37 and opacities near 1."""
    return np.unique(np.concatenate([
        np.linspace(0.0, 1.0, 400001), np.logspace(-37, -1, 4000),
        1.0 - np.logspace(-7.2, -1, 4000), [F.EXACT_F_BELOW, 0.5, 1.0 - 2.0**-24],
    ]).astype(np.float32)).astype(np.float64)


def lacroute64(a: np.ndarray, n: int) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return -np.expm1(np.log1p(-a) / n)


def test_fits_are_below_float32_rounding():
    f = np.linspace(np.sqrt(0.5) - 1.0, np.sqrt(2.0) - 1.0, 100001)
    q = np.polyval(F.LOG2_COEFFICIENTS[::-1], f)
    assert np.max(np.abs(q / F._log2_1p_over_f(f) - 1.0)) < 2**-24
    g = np.linspace(-0.5, 0.5, 100001)
    r = np.polyval(F.EXP2M1_COEFFICIENTS[::-1], g)
    assert np.max(np.abs(r / F._exp2m1_over_f(g) - 1.0)) < 2**-24


@pytest.mark.parametrize("form", [F.lacroute, F.lacroute_polynomial])
@pytest.mark.parametrize("n", OVERSAMPLINGS)
def test_lacroute_matches_float64(llvm, n, form):
    a = float32_opacities()
    got = np.asarray(form(mi.Float(a.astype(np.float32)), n), np.float64)
    want = lacroute64(a, n)
    normal = want >= FLOAT32_TINY
    rel = np.abs(got[normal] - want[normal]) / want[normal]
    worst = np.argmax(rel)
    assert rel[worst] <= RTOL, f"a = {a[normal][worst]!r}: {got[normal][worst]!r} vs " \
                               f"{want[normal][worst]!r}"
    assert np.all(got[~normal] <= FLOAT32_TINY)  # denormal results flush to 0, never negative
    assert np.all((got >= 0.0) & (got <= 1.0))
    assert got[a == 1.0][0] == 1.0 and got[a == 0.0][0] == 0.0
    assert not np.signbit(got[a == 0.0][0])  # +0, so that 1 - a' is exactly 1


def test_square_roots_at_powers_of_two():
    assert [F.square_roots(n) for n in (1, 2, 3, 4, 5, 8, 16, 64)] == \
        [None, 1, None, 2, None, 3, None, None]  # 16 and up: beyond MAX_SQUARE_ROOTS


@pytest.mark.parametrize("n", [2, 4, 8])
def test_square_roots_are_their_own_form(llvm, n):
    """The render's form at N = 2^k is the square roots' (not the polynomials', which
    differ from it by a few ulps at some opacities)."""
    a = mi.Float(np.linspace(0.0, 1.0, 10001, dtype=np.float32))
    roots = np.asarray(F.lacroute_by_square_roots(a, F.square_roots(n)))
    np.testing.assert_array_equal(np.asarray(F.lacroute(a, n)), roots)
    assert np.any(roots != np.asarray(F.lacroute_polynomial(a, n)))


def test_reduction_edge_at_sqrt_half(llvm):
    """Every float32 opacity within 4096 ulps of 1 - sqrt(1/2), where 1 - a changes exponent
    (the f = -a shortcut must switch exactly there)."""
    edge = np.float32(F.EXACT_F_BELOW)
    steps = np.arange(-4096, 4097, dtype=np.int64)
    a = (edge.view(np.int32).astype(np.int64) + steps).astype(np.int32).view(np.float32)
    a64 = a.astype(np.float64)
    for n in (2, 5, 16):
        got = np.asarray(F.lacroute_polynomial(mi.Float(a), n), np.float64)
        np.testing.assert_allclose(got, lacroute64(a64, n), rtol=RTOL)


def test_small_opacities_keep_relative_precision(llvm):
    """1 - a rounds to 1 for a < 2^-25; the reduction takes f = -a there instead."""
    a = np.float32(1e-9)
    for n in (3, 4):  # the polynomials, the square roots
        got = float(np.asarray(F.lacroute(mi.Float(a), n))[0])
        assert got == pytest.approx(float(a) / n, rel=RTOL)


def test_log2_and_exp2m1_alone(llvm):
    a = float32_opacities()
    got = np.asarray(F.log2_transparency(mi.Float(a.astype(np.float32))), np.float64)
    with np.errstate(divide="ignore"):
        want = np.log1p(-a) / np.log(2.0)
    finite = np.isfinite(want) & (want != 0.0)
    np.testing.assert_allclose(got[finite], want[finite], rtol=RTOL)
    assert got[a == 1.0][0] == -np.inf
    z = np.concatenate([-np.logspace(-30, 2.5, 4000), [0.0, -np.inf]]).astype(np.float32)
    got = np.asarray(F.exp2m1(mi.Float(z)), np.float64)
    want = np.expm1(z.astype(np.float64) * np.log(2.0))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=0)


def test_polynomials_only_on_the_llvm_primal_path(llvm):
    a = mi.Float(0.3)
    assert F.uses_polynomials(a)
    assert not F.uses_polynomials(0.3)  # Python floats (scalar variants)
    assert not F.uses_polynomials(dr.llvm.Float64(0.3))  # the bit tricks are float32's
    dr.enable_grad(a)
    assert not F.uses_polynomials(a)  # bit manipulation has no derivative
    # with gradients the correction is the differentiable log1p/expm1 form, same values
    got = C.correct_lacroute([a] * 4)[0]
    dr.backward(got)
    assert float(dr.grad(a)[0]) == pytest.approx(0.25 * 0.7 ** (0.25 - 1.0), rel=1e-6)


@pytest.mark.parametrize("n", [2, 5, 16])
def test_polynomial_and_precise_forms_agree(llvm, rng, n):
    a = rng.random((n, 4096)).astype(np.float32)
    stack = lanes(a)
    fast = np.stack([np.asarray(v, np.float64) for v in C.correct_lacroute(stack)])
    precise = np.stack([np.asarray(v, np.float64) for v in C.correct_lacroute_precise(stack)])
    np.testing.assert_allclose(fast, precise, rtol=2 * RTOL)
