r"""Float64 twin of :mod:`mi_opacorr.corrections`: the opacity corrections of one voxel.

Opacity stacks have the ``N`` samples of a voxel on axis 0 (``alphas[0]`` is the unit
sample). Formulas (Lee & Newman; Lacroute):

* ``lacroute``: :math:`a' = 1 - (1 - a)^{1/N}`;
* ``newman``: :math:`a_i' = p a_i` with ``p`` the root in [0, 1] of the quadratic through
  ``p = 0, 1/2, 1`` of :math:`F(p) = \prod_i (1 - p a_i) - (1 - a_1)`;
* ``exact``: the same with the exact root of ``F`` (here by bisection);
* ``geometric``: one ``p`` per voxel, but for the voxel transparency
  :math:`(\prod_i (1 - a_i))^{1/N}` (Lacroute's), see :func:`correct_geometric`.
"""

from __future__ import annotations

import numpy as np

HALF = 0.5


def correct_none(alphas: np.ndarray) -> np.ndarray:
    """No correction."""
    return np.asarray(alphas, np.float64)


def correct_lacroute(alphas: np.ndarray) -> np.ndarray:
    r""":math:`a' = 1 - (1 - a)^{1/N}`, evaluated as ``-expm1(log1p(-a) / N)``."""
    alphas = np.asarray(alphas, np.float64)
    with np.errstate(divide="ignore"):
        return -np.expm1(np.log1p(-alphas) / alphas.shape[0])


def newman_residual(alphas: np.ndarray, p: float | np.ndarray) -> np.ndarray:
    r""":math:`F(p) = \prod_i (1 - p a_i) - (1 - a_1)` (direct form; float64 is enough here)."""
    alphas = np.asarray(alphas, np.float64)
    return np.prod(1.0 - p * alphas, axis=0) - (1.0 - alphas[0])


def quadratic_fit(F0, Fh, F1):
    """Coefficients of the quadratic through ``(0, F0), (1/2, Fh), (1, F1)``."""
    vandermonde = np.array([[1.0, 0.0, 0.0], [1.0, HALF, HALF**2], [1.0, 1.0, 1.0]])
    coeffs = np.linalg.solve(vandermonde, np.stack([F0, Fh, F1]).reshape(3, -1))
    return coeffs.reshape((3,) + np.shape(F0))


def quadratic_root_unit(c0, c1, c2) -> np.ndarray:
    """Root in [0, 1] of ``c0 + c1 p + c2 p^2`` given ``c0 > 0 > c0 + c1 + c2``.

    Independent of the Dr.Jit version's case analysis: both real roots from the textbook
    formula (the linear root where ``c2 = 0``), keeping the one nearest to [0, 1], clamped.
    Float64 makes the textbook formula's cancellation harmless at the tested tolerances.
    """
    c0, c1, c2 = (np.atleast_1d(np.asarray(c, np.float64)) for c in (c0, c1, c2))
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(c1 * c1 - 4.0 * c2 * c0, 0.0))  # a near-double root: vertex
        quadratic = np.stack([(-c1 - sq) / (2.0 * c2), (-c1 + sq) / (2.0 * c2)])
        linear = -c0 / c1
    roots = np.where(np.abs(c2) > 1e-300, quadratic, linear[None])
    roots = np.where(np.isfinite(roots), roots, np.inf)
    distance = np.abs(np.clip(roots, 0.0, 1.0) - roots)
    best = np.take_along_axis(roots, np.argmin(distance, axis=0)[None], axis=0)[0]
    return np.clip(best, 0.0, 1.0)


def newman_scale(alphas: np.ndarray) -> np.ndarray:
    """The paper's quadratic-fit ``p``, with the degenerate cases of the Dr.Jit version:
    ``p = 0`` when ``a_1 = 0`` (all-zero voxel included), ``p = 1`` when ``F(1) >= 0``."""
    alphas = np.asarray(alphas, np.float64)
    F0 = alphas[0]
    Fh = newman_residual(alphas, HALF)
    F1 = newman_residual(alphas, 1.0)
    p = np.ones(np.shape(F0))
    solve = (F0 > 0.0) & (F1 < 0.0)
    if np.any(solve):
        c0, c1, c2 = quadratic_fit(F0[solve], Fh[solve], F1[solve])
        p[solve] = quadratic_root_unit(c0, c1, c2)
    p[F0 <= 0.0] = 0.0
    return p


def newman_scale_exact(alphas: np.ndarray) -> np.ndarray:
    """The exact root of ``F`` on [0, 1] by bisection (F is decreasing in p), with the
    degenerate cases of :func:`newman_scale` (``a_1 = 0``: 0, else ``F(1) >= 0``: 1)."""
    alphas = np.asarray(alphas, np.float64)
    lo = np.zeros(alphas.shape[1:])
    hi = np.ones(alphas.shape[1:])
    for _ in range(60):  # 2^-60 < float64 resolution on [0, 1]
        mid = 0.5 * (lo + hi)
        positive = newman_residual(alphas, mid) > 0.0
        lo = np.where(positive, mid, lo)
        hi = np.where(positive, hi, mid)
    p = np.where(newman_residual(alphas, 1.0) >= 0.0, 1.0, 0.5 * (lo + hi))
    return np.where(alphas[0] <= 0.0, 0.0, p)  # a_1 = 0 first, as in newman_scale


def correct_newman(alphas: np.ndarray) -> np.ndarray:
    """All N samples of a voxel scaled by the same quadratic-fit ``p``."""
    alphas = np.asarray(alphas, np.float64)
    return newman_scale(alphas)[None] * alphas


def correct_exact(alphas: np.ndarray) -> np.ndarray:
    """All N samples of a voxel scaled by the exact root of F (bisection)."""
    alphas = np.asarray(alphas, np.float64)
    return newman_scale_exact(alphas)[None] * alphas


#: Newton steps of the geometric mode; equals corrections.GEOMETRIC_ITERATIONS (tested).
GEOMETRIC_ITERATIONS = 1


def correct_geometric(alphas: np.ndarray, iterations: int = GEOMETRIC_ITERATIONS) -> np.ndarray:
    """The geometric mode, same algorithm as the Dr.Jit version in float64: target
    ``T_v = (prod (1 - a_i))^(1/N)``; ``p`` from the tangent start of ``P^(1/N) - T_v^(1/N)``
    and ``iterations`` Newton steps on ``P - T_v``; samples scaled by ``p``; the last sample's
    opacity set so the voxel transparency is exactly ``T_v``."""
    a = np.asarray(alphas, np.float64)
    n = a.shape[0]
    if n == 1:
        return a.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        log_P1 = np.sum(np.log1p(-a), axis=0)
        target = np.exp(log_P1 / n)
        S = a.sum(axis=0)
        p = np.clip(n * (1.0 - np.exp(log_P1 / n**2)) / np.where(S > 0, S, 1.0), 0.0, 1.0)
        for _ in range(iterations):
            P = np.prod(1.0 - p * a, axis=0)
            dP = -np.sum(a * P / (1.0 - p * a), axis=0)
            dP = np.where(np.isfinite(dP) & (dP < 0), dP, -1.0)
            p = np.clip(p - (P - target) / dP, 0.0, 1.0)
        opaque = a.max(axis=0) >= 1.0
        p = np.where(S <= 0, 0.0, np.where(opaque, 1.0, p))
        out = p[None] * a
        Q = np.prod(1.0 - out[:-1], axis=0)
        last = np.clip(1.0 - target / np.where(Q > 0, Q, 1.0), 0.0, 1.0)
        out[-1] = np.where(opaque | (Q <= 0), out[-1], last)
    return out


CORRECTION_FUNCTIONS = {
    "none": correct_none,
    "lacroute": correct_lacroute,
    "newman": correct_newman,
    "exact": correct_exact,
    "geometric": correct_geometric,
}


def correct(mode: str, alphas: np.ndarray) -> np.ndarray:
    """Apply correction ``mode`` to a stack of voxel samples (``N`` on axis 0)."""
    if np.shape(alphas)[0] == 1:
        return np.asarray(alphas, np.float64)  # N = 1: every mode is the unit render
    return CORRECTION_FUNCTIONS[mode](alphas)
