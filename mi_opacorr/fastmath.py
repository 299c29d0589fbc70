r"""Lacroute's per-sample correction :math:`1 - (1 - a)^{1/N}` with cheap, accurate float32
arithmetic on the LLVM backend: square roots at N = 2, 4, 8, short polynomials elsewhere.

Dr.Jit's ``dr.log``/``dr.exp`` on the LLVM backend are general-purpose (full argument range,
special values, denormals). Lacroute's correction needs neither: its argument ``1 - a`` lies in
[0, 1] and its exponent ``log2(1 - a) / N`` in [-inf, 0]. Evaluated as

.. math::  a' = -\operatorname{exp2m1}\big(\log_2(1 - a) / N\big)

with both functions reduced to a short polynomial (degrees :data:`LOG2_DEGREE` and
:data:`EXP2M1_DEGREE`), the correction costs less (renders take 1.07-1.31x longer with
Dr.Jit's functions: scripts/bench_optimizations.py, scripts/per_voxel_study.py), with an error
of a few float32 ulps (measured: relative error <= 3.3e-7 against float64 for every float32 a
in [0, 1] with a normal result and N <= 64, against 2.3e-7 for the ``log1p``/``expm1`` form;
``a / N`` kept for tiny ``a``, exactly 1 at a = 1; tests/test_fastmath.py).

* ``log2(1 - a)``: ``1 - a = m 2^e`` with ``m`` in [sqrt(1/2), sqrt(2)) (bit manipulation),
  ``log2 m = f q(f)`` with ``f = m - 1``. Where ``e = 0`` the rounding of ``1 - a`` is avoided
  by taking ``f = -a`` exactly, so small opacities keep their relative precision.
* ``exp2m1(z) = 2^z - 1``: ``z = n + f`` with ``n = round(z)``, ``|f| <= 1/2``;
  ``2^f - 1 = f r(f)``, then ``2^n (1 + f r) - 1`` (``n`` added to the exponent bits). For
  ``n = 0`` the result is ``f r(f)`` without cancellation.

Where ``N = 2^k`` (2, 4, 8: :data:`MAX_SQUARE_ROOTS`) the correction is exact algebra
instead, :math:`a' = a / \prod_{j=1}^{k} (1 + (1 - a)^{1/2^j})`: ``k`` correctly rounded
square roots and one division, cheaper still (renders timed against the polynomials:
bench_user_path ``--polynomial``, docs/benchmarks.md) and more accurate (relative error <= 2.8e-7
at N = 8, 1.1e-7 at N = 2; tests/test_fastmath.py).

The polynomials are least-squares Chebyshev fits of ``log2(1 + f) / f`` and ``(2^f - 1) / f``
computed once at import (float64, deterministic). Only the primal LLVM path uses them:
Python floats (``scalar_*``), CUDA (whose ``lg2``/``ex2`` are hardware instructions) and arrays
with gradients tracked (bit manipulation has no derivative) take the ``log1p``/``expm1`` form
of :func:`mi_opacorr.corrections.correct_lacroute_precise`.
"""

from __future__ import annotations

import math
from typing import Any

import drjit as dr
import numpy as np

#: Degree of the polynomial q in log2(1 + f) = f q(f) on [sqrt(1/2) - 1, sqrt(2) - 1]
#: (fit error 2.7e-8 relative, below float32's 6e-8 ulp; degree 7 would be 1.7e-7).
LOG2_DEGREE = 8

#: Degree of r in 2^f - 1 = f r(f) on [-1/2, 1/2] (fit error 1.2e-8 relative; degree 4: 5e-7).
EXP2M1_DEGREE = 5

#: Float32 bit pattern of sqrt(1/2): the lower end of the mantissa range of the log reduction.
SQRT_HALF_BITS = 0x3F3504F3

#: Mantissa mask and exponent shift of IEEE 754 float32.
MANTISSA_MASK = 0x7FFFFF
MANTISSA_BITS = 23

#: Opacity up to which ``1 - a`` has exponent 0 in the reduction (``1 - a >= sqrt(1/2)``),
#: so that ``f = -a`` exactly (the code tests the exponent itself; tests probe this edge).
EXACT_F_BELOW = 1.0 - math.sqrt(0.5)

#: Lower clamp of the exponent of exp2m1: 2^-64 - 1 is -1 in float32, and ``n`` stays a
#: valid exponent shift (``-inf`` at a = 1 comes in as this).
EXP2_MIN = -64.0

#: Largest ``k`` for which ``N = 2^k`` takes the square roots instead of the polynomials
#: (:func:`lacroute_by_square_roots`; measured in bench_user_path ``--polynomial``).
MAX_SQUARE_ROOTS = 3

#: Fit sample count per polynomial (Chebyshev nodes).
_FIT_NODES = 4096


def _chebyshev_fit(function, lo: float, hi: float, degree: int) -> tuple[float, ...]:
    """Monomial coefficients (lowest first) of a least-squares Chebyshev fit on [lo, hi]."""
    k = np.arange(_FIT_NODES)
    x = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.cos(np.pi * (k + 0.5) / _FIT_NODES)
    series = np.polynomial.chebyshev.Chebyshev.fit(x, function(x), degree, domain=[lo, hi])
    return tuple(float(c) for c in series.convert(kind=np.polynomial.Polynomial).coef)


def _log2_1p_over_f(f: np.ndarray) -> np.ndarray:
    safe = np.where(f == 0.0, 1.0, f)
    return np.where(f == 0.0, 1.0 / math.log(2.0), np.log1p(safe) / (safe * math.log(2.0)))


def _exp2m1_over_f(f: np.ndarray) -> np.ndarray:
    safe = np.where(f == 0.0, 1.0, f)
    return np.where(f == 0.0, math.log(2.0), np.expm1(safe * math.log(2.0)) / safe)


#: Coefficients of q (log2) and r (exp2m1), lowest degree first.
LOG2_COEFFICIENTS = _chebyshev_fit(_log2_1p_over_f, math.sqrt(0.5) - 1.0, math.sqrt(2.0) - 1.0,
                                   LOG2_DEGREE)
EXP2M1_COEFFICIENTS = _chebyshev_fit(_exp2m1_over_f, -0.5, 0.5, EXP2M1_DEGREE)


def _horner(coefficients: tuple[float, ...], x: Any) -> Any:
    out = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        out = dr.fma(out, x, c)
    return out


def uses_polynomials(a: Any) -> bool:
    """Whether :func:`lacroute` takes the polynomial path for ``a`` (decided at trace time)."""
    return (isinstance(a, dr.ArrayBase) and dr.backend_v(a) == dr.JitBackend.LLVM
            and dr.type_v(a) == dr.VarType.Float32 and not dr.grad_enabled(a))


def log2_transparency(a: Any) -> Any:
    """``log2(1 - a)`` for opacities ``a`` in [0, 1] (``-inf`` at 1), relative error a few
    ulps, exact ``-a / ln 2`` behaviour for small ``a``. LLVM float32 arrays only."""
    Float = type(a)
    Int = dr.int32_array_t(Float)
    x = 1.0 - a
    shifted = dr.reinterpret_array(Int, x) - SQRT_HALF_BITS
    exponent = shifted >> MANTISSA_BITS  # arithmetic shift: e of 1 - a = m 2^e
    m = dr.reinterpret_array(Float, (shifted & MANTISSA_MASK) + SQRT_HALF_BITS)
    # where 1 - a needs no exponent (e = 0), f = (1 - a) - 1 = -a exactly, unrounded
    f = dr.select(exponent == 0, -a, m - 1.0)
    log2 = dr.fma(f, _horner(LOG2_COEFFICIENTS, f), Float(exponent))
    return dr.select(a >= 1.0, -math.inf, log2)


def exp2m1(z: Any) -> Any:
    """``2^z - 1`` for ``z <= 0`` (``-1`` at ``-inf``), relative error a few ulps, no
    cancellation for small ``|z|``. LLVM float32 arrays only."""
    Float = type(z)
    Int = dr.int32_array_t(Float)
    z = dr.maximum(z, EXP2_MIN)
    n = dr.round(z)
    f = z - n
    small = f * _horner(EXP2M1_COEFFICIENTS, f)     # 2^f - 1, |f| <= 1/2
    scaled = dr.reinterpret_array(                   # 2^n (1 + small): n added to the exponent
        Float, dr.reinterpret_array(Int, 1.0 + small) + (Int(n) << MANTISSA_BITS))
    return dr.select(n == 0.0, small, scaled - 1.0)


def lacroute(a: Any, oversampling: int) -> Any:
    """Lacroute's ``1 - (1 - a)^{1/N}`` (LLVM float32 arrays): by square roots where ``N``
    is a power of two up to ``2^MAX_SQUARE_ROOTS``, else by the polynomials."""
    roots = square_roots(oversampling)
    if roots is not None:
        return lacroute_by_square_roots(a, roots)
    return lacroute_polynomial(a, oversampling)


def lacroute_polynomial(a: Any, oversampling: int) -> Any:
    """Lacroute's ``1 - (1 - a)^{1/N}`` by the polynomials, any ``N``."""
    return 0.0 - exp2m1(log2_transparency(a) * (1.0 / oversampling))  # +0, not -0, at a = 0


def square_roots(oversampling: int) -> int | None:
    """``k`` where ``N = 2^k`` takes :func:`lacroute_by_square_roots`, else None."""
    k = oversampling.bit_length() - 1
    if oversampling == 1 << k and 1 <= k <= MAX_SQUARE_ROOTS:
        return k
    return None


def lacroute_by_square_roots(a: Any, k: int) -> Any:
    r"""Lacroute's correction at ``N = 2^k``, cancellation-free:
    :math:`1 - t^{1/2^k} = a / \prod_{j=1}^{k} (1 + t^{1/2^j})` with :math:`t = 1 - a`
    (from :math:`1 - s^2 = (1 - s)(1 + s)`, ``k`` times). The numerator is ``a`` itself, so
    small opacities keep their relative precision; each square root, sum, product and the
    division round once (correctly rounded IEEE operations), about ``4k`` half-ulps in
    all. ``1 - a`` rounds for ``a < 1/2``, but the denominator hardly depends on it (its
    slope is at most 1/sqrt 2 there against a value near 2^k). Exactly ``a / 2^k`` at
    ``a = 0`` (+0) and 1 at ``a = 1``."""
    root = dr.sqrt(1.0 - a)
    denominator = 1.0 + root
    for _ in range(k - 1):
        root = dr.sqrt(root)
        denominator = denominator * (1.0 + root)
    return a / denominator
