r"""Opacity corrections for oversampled ray casting, as small pure Dr.Jit functions.

Each function takes the opacities of the ``N`` samples of one unit step (one voxel) as a Python
list of Dr.Jit arrays (``alphas[0]`` is the *unit sample*) and returns the corrected list. The
list length ``N`` is known at trace time, so every loop below unrolls into straight-line code.
The functions also run on plain Python floats (the ``scalar_*`` variants). Their float64 numpy
twins live in :mod:`mi_opacorr.twin.corrections`; tests compare the two directly.

Opacities must already lie in ``[0, 1]`` (the transfer function clamps them).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import drjit as dr

from . import fastmath

#: Correction modes, in the order the documentation lists them.
CORRECTIONS = ("none", "lacroute", "newman", "exact", "geometric")

#: Safeguarded Newton iterations of the exact root. Measured (tests/test_stability.py) on
#: 40000 random and adversarial voxels per N (mixtures of 0, 1, 1e-8, 1 - 1e-7, near-1 and
#: descending ramps): nine reach |p - p*| <= 2.4e-7 in float32 for every N <= 64, eight
#: 9.6e-7 and seven 1.3e-4. The slow cases start at p ~ 1 with a unit sample near 1, where
#: H behaves like x^(1/N) and each early step gains only a factor ~N.
EXACT_ITERATIONS = 9

#: Factors per group when summing log P over a voxel (see _geometric_target).
LOG_GROUP = 4

#: Newton steps of the geometric mode. One is needed: from the tangent start (never left of
#: the root) one step on the convex product lands at or below the root, which the last-sample
#: fix-up needs to be feasible. More do not change the image: Marschner-Lobb errors with 0, 1
#: and 2 steps agree to 1e-4 relative (they only move colour weight inside a voxel).
GEOMETRIC_ITERATIONS = 1

#: Largest starting point of the exact root: the largest float32 below 1.
EXACT_START_MAX = 1.0 - 2.0**-24

#: Smallest normal float32. The JIT flushes denormals in some operations and not in others,
#: so a denormal ``a_max`` would make ``1 / a_max`` overflow to inf and ``0 * inf`` a NaN in
#: the exact root's bracket (found by the hypothesis test at a = 2^-149); opacities below
#: this count as zero there.
FLOAT32_TINY = 2.0**-126

# p at which the paper samples F(p) to fit its quadratic: 0, HALF and 1.
HALF = 0.5

#: expm1's Taylor coefficients 1/k!, k = 1..8, and the radius where the series is used.
EXPM1_TAYLOR = tuple(1.0 / math.factorial(k) for k in range(1, 9))
EXPM1_SERIES_RADIUS = 0.5

# Voxel transparency below which F is evaluated from the direct product (see newman_residual).
DIRECT_FORM_BELOW = 0.5


def log1p(x: Any) -> Any:
    """``log(1 + x)`` accurate for small ``|x|`` (Dr.Jit has no ``log1p``).

    Divisions are guarded rather than left to produce inf/NaN in the lanes ``select`` discards:
    Python floats (scalar variants) raise on division by zero, and NaN in a discarded branch
    still poisons reverse-mode derivatives.

    Kahan's trick: with ``u = fl(1 + x)``, ``log(u) * x / (u - 1)`` cancels the rounding error
    of ``u``. Exact ``x`` when ``u == 1``; ``-inf`` at ``x = -1``.
    """
    u = 1.0 + x
    exact = u == 1.0
    return dr.select(exact, x, dr.log(u) * (x / dr.select(exact, 1.0, u - 1.0)))


def expm1(x: Any) -> Any:
    """``exp(x) - 1`` accurate for small ``|x|`` (Dr.Jit has no ``expm1``).

    For ``|x| <= 1/2`` the Taylor polynomial through ``x^8`` (truncation below 1e-8
    relative, 8 multiply-adds); beyond it ``exp(x) - 1`` has no cancellation to speak of
    (relative error < 1.5e-7). Cheaper than Kahan's ``(u - 1) x / log(u)``, which needs a
    ``log`` and a division on top of the ``exp``. Returns -1 where ``exp`` underflows.
    """
    series = x * EXPM1_TAYLOR[-1] + EXPM1_TAYLOR[-2]
    for c in reversed(EXPM1_TAYLOR[:-2]):
        series = dr.fma(series, x, c)
    series = series * x
    return dr.select(dr.abs(x) <= EXPM1_SERIES_RADIUS, series, dr.exp(x) - 1.0)


def correct_none(alphas: Sequence[Any]) -> list[Any]:
    """No correction: every sample keeps its per-unit-step opacity."""
    return list(alphas)


def correct_lacroute(alphas: Sequence[Any]) -> list[Any]:
    r"""Lacroute/Lichtenbelt: :math:`a' = 1 - (1 - a)^{1/N}` per sample.

    On the LLVM backend's primal path by the short polynomials of :mod:`mi_opacorr.fastmath`
    (same accuracy, cheaper); elsewhere (Python floats, CUDA, arrays with
    gradients) by :func:`correct_lacroute_precise`.
    """
    polynomials = all(fastmath.uses_polynomials(a) for a in alphas)  # trace time: types
    return [lacroute_sample(a, len(alphas), polynomials) for a in alphas]


def lacroute_sample(a: Any, oversampling: int, polynomials: bool | None = None) -> Any:
    """One sample's :func:`correct_lacroute` at ``N = oversampling`` (``polynomials``: by
    :mod:`mi_opacorr.fastmath`; None: where ``a``'s type takes them)."""
    if polynomials is None:
        polynomials = fastmath.uses_polynomials(a)
    if polynomials:
        return fastmath.lacroute(a, oversampling)
    return -expm1(log1p(-a) * (1.0 / oversampling))


def correct_lacroute_precise(alphas: Sequence[Any]) -> list[Any]:
    r"""Lacroute's :math:`1 - (1 - a)^{1/N}` as ``-expm1(log1p(-a) / N)``: Dr.Jit's ``log`` and
    ``exp``, full relative precision for small ``a`` (the naive form returns 0 for
    ``a < 2^-24 N`` in float32), exactly 1 at ``a = 1``, differentiable."""
    return [lacroute_sample(a, len(alphas), polynomials=False) for a in alphas]


def transparency_terms(alphas: Sequence[Any], p: Any) -> tuple[Any, Any, Any]:
    r"""``(P, P - 1, dP/dp)`` of :math:`P(p) = \prod_i (1 - p a_i)` in about ``3N``
    multiply-adds, combined pairwise as a tree.

    ``P - 1`` is built without cancellation: two partial products combine as
    :math:`D = D_1 + D_2 P_1` (from :math:`(1 + D_1)(1 + D_2) - 1`), a sum of two terms of the
    same sign, so small opacities (where the product rounds to 1 in float32) keep their
    contribution, unlike the naive ``P - 1``. The tree (depth ``log2 N``) rather than a
    left-to-right recurrence (depth ``N``) matters for speed: the JIT runs one SIMD packet at
    a time per thread, so a long chain of dependent multiply-adds waits on their latency.
    """
    terms = [(1.0 - p * a, -p * a, -a) for a in alphas]
    while len(terms) > 1:
        merged = []
        for k in range(0, len(terms) - 1, 2):
            (P1, D1, dP1), (P2, D2, dP2) = terms[k], terms[k + 1]
            merged.append((P1 * P2, dr.fma(D2, P1, D1), dr.fma(dP1, P2, P1 * dP2)))
        if len(terms) % 2:
            merged.append(terms[-1])
        terms = merged
    return terms[0]


def newman_residual(alphas: Sequence[Any], p: Any) -> Any:
    r"""The paper's :math:`F(p) = \prod_i (1 - p a_i) - (1 - a_1)`, accurate in float32.

    Two algebraically equal forms, each accurate where the other is not:

    * ``a_1 + D`` with ``D = prod - 1`` from :func:`transparency_terms`: no cancellation
      when the product is near 1 (small opacities), where the direct form rounds to 0;
    * ``prod - (1 - a_1)`` from the direct product: relative accuracy ~N ulp when the product
      is small (opacities near 1), where ``a_1 + D`` cancels two numbers near 1.

    The form is chosen per voxel by the size of the product (threshold 1/2). At the fit's
    points ``p = 1/2`` and ``1`` the products ``p a_i`` are exact, so both forms are too.
    """
    T, D, _ = transparency_terms(alphas, p)  # the unused derivative is dropped by the JIT
    return dr.select(T < DIRECT_FORM_BELOW, T - (1.0 - alphas[0]), alphas[0] + D)


def quadratic_fit(F0: Any, Fh: Any, F1: Any) -> tuple[Any, Any, Any]:
    r"""Coefficients ``(c0, c1, c2)`` of the quadratic through ``(0, F0), (1/2, Fh), (1, F1)``.

    The paper's fixed inverse of the Vandermonde matrix of ``p = 0, 1/2, 1``.
    """
    return F0, -3.0 * F0 + 4.0 * Fh - F1, 2.0 * F0 - 4.0 * Fh + 2.0 * F1


def quadratic_root_unit(c0: Any, c1: Any, c2: Any) -> Any:
    r"""The root in ``[0, 1]`` of ``c0 + c1 p + c2 p^2`` when ``c0 > 0 > c0 + c1 + c2``.

    The sign change on ``[0, 1]`` means exactly one root lies there. Stable (citardauq) form:
    ``q = -(c1 + sign(c1) sqrt(disc)) / 2``; for ``c1 < 0`` the root is ``c0 / q`` (the smaller
    one, never ``0/0`` since ``q >= |c1| / 2 > 0``), otherwise the parabola is concave
    (``c2 < -(c0 + c1) < 0``) and the root is ``q / c2``. No cancellation in either. The
    result is clamped to ``[0, 1]`` against rounding.
    """
    disc = dr.maximum(c1 * c1 - 4.0 * c2 * c0, 0.0)
    q = -0.5 * (c1 + dr.copysign(dr.sqrt(disc), c1))
    # The guards only matter outside the precondition (the caller selects another answer
    # there); they keep scalar variants from raising ZeroDivisionError and AD from NaN.
    root = dr.select(c1 < 0.0, c0 / dr.select(q == 0.0, 1.0, q), q / dr.select(c2 == 0.0, -1.0, c2))
    return dr.clip(root, 0.0, 1.0)


def newman_scale(alphas: Sequence[Any]) -> Any:
    r"""The paper's per-voxel scale ``p``: the quadratic fit of :math:`F` solved on ``[0, 1]``.

    Degenerate voxels, by design:

    * ``a_1 = 0`` (``F(0) = 0``): ``p = 0``, so the whole voxel is transparent. This is the
      method's own answer (the root of ``F`` is 0), not a numerical accident.
    * all-zero voxel (the fit is 0/0): ``p = 0``; any ``p`` gives the same (empty) result.
    * ``F(1) >= 0`` (no sign change, e.g. ``a_1 = 1``, or later samples ~0): ``p = 1``, where
      ``F`` (decreasing in ``p``) comes closest to zero.
    * ``N = 1``: ``F(1) = 0`` exactly, so ``p = 1``: the unit render.
    """
    F0 = alphas[0]
    Fh = newman_residual(alphas, HALF)
    F1 = newman_residual(alphas, 1.0)
    root = quadratic_root_unit(*quadratic_fit(F0, Fh, F1))
    return dr.select(F0 <= 0.0, 0.0, dr.select(F1 >= 0.0, 1.0, root))


def correct_newman(alphas: Sequence[Any]) -> list[Any]:
    """Lee & Newman: every sample of the voxel scaled by the same ``p`` (:func:`newman_scale`)."""
    p = newman_scale(alphas)
    return [p * a for a in alphas]


def exact_scale(alphas: Sequence[Any], iterations: int = EXACT_ITERATIONS) -> Any:
    r"""The exact root ``p`` in [0, 1] of :math:`\prod_i (1 - p a_i) = 1 - a_1`.

    Safeguarded Newton on the geometric-mean form
    :math:`H(p) = P(p)^{1/N} - (1 - a_1)^{1/N}`, :math:`P = \prod_i (1 - p a_i)`:

    * ``H`` is concave and decreasing (a geometric mean of affine functions), so from the
      tangent start ``p_0 = N (1 - (1 - a_1)^{1/N}) / \sum a_i`` (the root of the tangent at
      0, never left of the root) Newton descends monotonically; for a homogeneous voxel ``H``
      is linear and ``p_0`` is already exact.
    * Float32: both terms are evaluated "minus one" (``expm1(log P / N)`` with
      ``log P = log1p(P - 1)`` from the cancellation-free product tree when ``P >= 1/2``, and
      ``expm1(log1p(-a_1) / N)``), so small opacities keep their precision.
    * A bracket ``[lo, hi]`` is kept, initialised from ``(1 - p a_max)^N <= P <= 1 - p a_max``
      and narrowed by every iterate; a Newton step that leaves it (e.g. ``P`` underflowing
      where later samples are opaque) is replaced by bisection.

    Each iteration costs ``3N`` multiply-adds (``P``, ``P - 1`` and ``P'``, see
    :func:`transparency_terms`),
    one ``log`` and one ``exp``. The degenerate cases are those of :func:`newman_scale`
    (``a_1 = 0``: 0; ``F(1) >= 0``: 1).
    """
    n = len(alphas)
    a1 = alphas[0]
    S, a_max = alphas[0], alphas[0]
    for a in alphas[1:]:
        S = S + a
        a_max = dr.maximum(a_max, a)
    target = expm1(log1p(-a1) * (1.0 / n))  # (1 - a_1)^(1/N) - 1, in [-1, 0]
    # Bracket from (1 - p a_max)^N <= P(p) <= 1 - p a_max at the root P = 1 - a_1:
    # (1 - (1 - a_1)^(1/N)) / a_max <= p* <= a_1 / a_max.
    inv_max = 1.0 / dr.select(a_max >= FLOAT32_TINY, a_max, 1.0)
    lo = dr.clip(-target * inv_max, 0.0, 1.0)
    hi = dr.clip(a1 * inv_max, lo, 1.0)
    # Start at the tangent root (never left of p*), inside the bracket and below 1: at p = 1
    # an opaque later sample makes P = 0, where the slope of H is infinite.
    p = dr.minimum(dr.minimum(-n * target / dr.select(S >= FLOAT32_TINY, S, 1.0), hi),
                   EXACT_START_MAX)
    p = dr.maximum(p, lo)
    for _ in range(iterations):
        P, D, dP = transparency_terms(alphas, p)
        log_P = _log_transparency(P, D)
        H_m1 = expm1(log_P * (1.0 / n))
        G = H_m1 - target
        right = G <= 0.0
        hi = dr.select(right, p, hi)
        lo = dr.select(right, lo, p)
        slope = (H_m1 + 1.0) * (dP / dr.select(P > 0.0, P, 1.0)) * (1.0 / n)
        newton = p - G / dr.select(slope < 0.0, slope, -1.0)
        inside = (newton >= lo) & (newton <= hi) & (P > 0.0) & (slope < 0.0)
        p = dr.select(inside, newton, 0.5 * (lo + hi))
    F1 = newman_residual(alphas, 1.0)
    return dr.select(a1 < FLOAT32_TINY, 0.0, dr.select(F1 >= 0.0, 1.0, p))


def correct_exact(alphas: Sequence[Any]) -> list[Any]:
    """The paper's per-voxel scaling with the exact root of F (:func:`exact_scale`)."""
    p = exact_scale(alphas)
    return [p * a for a in alphas]


def _log_transparency(P: Any, D: Any) -> Any:
    """``log P`` from ``P`` and ``D = P - 1`` with one ``log``: ``log(P)`` when ``P < 1/2``,
    else Kahan's ``log1p(D)``. (Selecting the argument, not the result, of the ``log``
    halves the cost against evaluating both forms.)"""
    direct = P < DIRECT_FORM_BELOW
    u = dr.select(direct, P, 1.0 + D)
    exact = (P >= DIRECT_FORM_BELOW) & (u == 1.0)  # no `~`: Python bools in scalar variants
    scale = dr.select(direct | exact, 1.0, D / dr.select(exact, 1.0, u - 1.0))
    return dr.select(exact, D, dr.log(u) * scale)


def _geometric_target(alphas: Sequence[Any]) -> tuple[Any, Any, Any, Any]:
    """``(opaque, sum a_i, T_v - 1, T_v^{1/N} - 1)`` for the geometric mode.

    ``log P(1)`` is summed over groups of :data:`LOG_GROUP` factors: a float32 product of
    many near-opaque factors underflows (32 samples of 0.999 give 1e-96), a group of four
    cannot (each factor is 0 or >= 2^-24). Each group uses the cancellation-free
    ``log1p(P - 1)`` when its product is >= 1/2.
    """
    n = len(alphas)
    S, a_max = alphas[0], alphas[0]
    for a in alphas[1:]:
        S = S + a
        a_max = dr.maximum(a_max, a)
    log_P1 = 0.0
    for start in range(0, n, LOG_GROUP):
        P, D, _ = transparency_terms(alphas[start:start + LOG_GROUP], 1.0)
        log_P1 = log_P1 + _log_transparency(P, D)
    return a_max >= 1.0, S, expm1(log_P1 * (1.0 / n)), expm1(log_P1 * (1.0 / (n * n)))


def geometric_scale(alphas: Sequence[Any], iterations: int | None = None) -> Any:
    r"""Per-voxel ``p`` for the geometric-mean voxel transparency
    :math:`T_v = (\prod_i (1 - a_i))^{1/N}`: an approximation from below of the root of
    :math:`\prod_i (1 - p a_i) = T_v` (:func:`correct_geometric` makes the transparency exact).

    * Start: the root of the tangent at ``p = 0`` of ``H = P^{1/N} - T_v^{1/N}``
      (``N (1 - T_v^{1/N}) / \sum a_i``): exact for homogeneous voxels, never left of the root
      (``H`` is concave).
    * ``iterations`` Newton steps on ``P(p) - T_v`` (``P`` is convex): the first lands at or
      left of the root, later ones climb monotonically, so the result never exceeds the root
      (for ``iterations >= 1``).
      ``3N`` multiply-adds each, no transcendental call; ``P - T_v`` is formed as
      ``(P - 1) - (T_v - 1)`` when ``P >= 1/2`` so small opacities keep their precision.
    """
    iterations = GEOMETRIC_ITERATIONS if iterations is None else iterations
    return _geometric_scale(alphas, _geometric_target(alphas), iterations)


def _geometric_scale(alphas, target, iterations: int) -> Any:
    n = len(alphas)
    _, S, target_m1, root_m1 = target
    p = dr.clip(-n * root_m1 / dr.select(S > 0.0, S, 1.0), 0.0, 1.0)
    for _ in range(iterations):
        P, D, dP = transparency_terms(alphas, p)
        G = dr.select(P < DIRECT_FORM_BELOW, P - (target_m1 + 1.0), D - target_m1)
        p = dr.clip(p - G / dr.select(dP < 0.0, dP, -1.0), 0.0, 1.0)
    return p


def correct_geometric(alphas: Sequence[Any]) -> list[Any]:
    r"""Per-voxel correction to Lacroute's voxel transparency, at the per-voxel cost.

    The voxel transparency is set to :math:`T_v = (\prod_i (1 - a_i))^{1/N}`, exactly the
    transparency Lacroute's per-sample correction gives the voxel (and, as N grows, the
    continuous transmittance over it), so the mode converges like ``lacroute``. As in
    ``newman`` the samples are scaled by one ``p`` (:func:`geometric_scale`: the tangent
    start and one Newton step, which lands at or below the root); the last sample then takes
    the opacity that makes the voxel's transparency equal ``T_v``,
    ``1 - T_v / \prod_{i<N} (1 - p a_i)``, which lies in [0, 1] because ``p`` does not
    exceed the root. So an error of ``p`` only moves colour weight within the voxel, never
    light through it.

    Degenerate voxels: all zero gives zero; an opaque sample (``T_v = 0``) gives ``p = 1``
    (the raw samples). Unlike ``newman``, a zero unit sample is not special.
    """
    if len(alphas) == 1:
        return list(alphas)  # T_v = 1 - a: the unit sample itself
    target = _geometric_target(alphas)
    opaque, S, target_m1, _ = target
    p = _geometric_scale(alphas, target, GEOMETRIC_ITERATIONS)
    p = dr.select(S <= 0.0, 0.0, dr.select(opaque, 1.0, p))
    out = [p * a for a in alphas[:-1]]
    # Transparency of the first N - 1 corrected samples, as Q and Q - 1 (dQ is unused and
    # dropped by the JIT).
    Q, Q_m1, _ = transparency_terms(out, 1.0)
    # 1 - T_v / Q = (Q - T_v) / Q, the numerator "minus one" when Q >= 1/2 (one division)
    excess = dr.select(Q < DIRECT_FORM_BELOW, Q - (target_m1 + 1.0), Q_m1 - target_m1)
    last = excess / dr.select(Q > 0.0, Q, 1.0)
    keep = opaque | (Q <= 0.0)  # `|`, not `~`: also right for Python bools (scalar variants)
    last = dr.select(keep, p * alphas[-1], dr.clip(last, 0.0, 1.0))
    return out + [last]


#: Correction functions by mode name (the built-in ones, then any registered).
CORRECTION_FUNCTIONS: dict[str, Callable[[Sequence[Any]], list[Any]]] = {
    "none": correct_none,
    "lacroute": correct_lacroute,
    "newman": correct_newman,
    "exact": correct_exact,
    "geometric": correct_geometric,
}

#: Mode names that are not per-voxel corrections but still taken (the integrator's own).
RESERVED_NAMES = ("preintegrated",)


def register_correction(name: str, function: Callable[[Sequence[Any]], list[Any]]) -> None:
    """Make ``function`` the correction ``name`` of ``opacorr`` integrators created afterwards.

    For experiments with new corrections (``scripts/per_voxel_study.py`` registers its
    candidates this way) without editing the package. ``function`` gets the opacities of one
    unit step's ``N`` samples as a list of Dr.Jit arrays (``[0]`` the unit sample) and returns
    the ``N`` corrected opacities, which must lie in [0, 1]; it is traced into the ray-march
    kernel, unrolled (``N`` is fixed) and, in differentiable renders, differentiated as traced.
    Built-in names cannot be replaced; registering a name again replaces the earlier function.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"register_correction: name must be an identifier, got {name!r}")
    if name in CORRECTIONS or name in RESERVED_NAMES:
        raise ValueError(f"register_correction: {name!r} is a built-in correction; built-in "
                         "names: " + ", ".join((*CORRECTIONS, *RESERVED_NAMES)))
    if not callable(function):
        raise TypeError(f"register_correction: function must be callable, got {function!r}")
    CORRECTION_FUNCTIONS[name] = function


def correction_names() -> tuple[str, ...]:
    """Every per-voxel correction an integrator created now accepts (built-in, registered)."""
    return tuple(CORRECTION_FUNCTIONS)


def sample_correction_for(name: str, oversampling: int) -> Callable[[Any], Any] | None:
    """The function that corrects one sample on its own, where the correction ``name`` needs
    nothing of the voxel's other samples (``none``, ``lacroute``, any correction at
    ``N = 1``): the same values as :func:`correction_for`'s, a sample at a time (the march's
    sample loop, :func:`mi_opacorr.march.sample_step`); None: a per-voxel correction."""
    if oversampling == 1 or name == "none":
        return lambda a: a
    if name == "lacroute":
        return functools.partial(lacroute_sample, oversampling=oversampling)
    return None


def correction_for(name: str, oversampling: int) -> Callable[[Sequence[Any]], list[Any]]:
    """The function that corrects one voxel's samples: :func:`correct_none` where no
    correction changes anything (``N = 1``, ``none``), so no correction code is traced."""
    if oversampling == 1 or name == "none":
        return correct_none
    return CORRECTION_FUNCTIONS[name]
