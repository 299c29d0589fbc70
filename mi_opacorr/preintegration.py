r"""Pre-integrated transfer function (Engel, Kraus & Ertl 2001) for the gray transfer function.

A ray segment between two consecutive samples with normalized data values ``s_f`` (front)
and ``s_b`` (back), ``s = clip(D / M, 0, 1)``, is integrated exactly under the assumption that
``s`` varies linearly along it. The optical model is the one every other mode approximates
(and :mod:`mi_opacorr.gold` integrates): opacity ``a = s`` per unit step, i.e. extinction
``sigma(s) = -ln(1 - s)`` per unit step, emission colour ``C = s``. For a segment of length
``l`` unit steps (``l = 1 / N``) and the fraction ``u`` in [0, 1] along it:

.. math::
    \tau(u) = l \int_0^u \sigma(s(v)) dv
            = l u \frac{\Sigma(s(u)) - \Sigma(s_f)}{s(u) - s_f}, \qquad
    \Sigma(s) = \int_0^s -\ln(1 - x) dx = s + (1 - s) \ln(1 - s),

exact for linear ``s`` (``Sigma`` is finite up to ``s = 1``, so a segment that touches full
opacity has finite optical depth unless both ends are 1). With ``A(u) = 1 - exp(-tau(u))``:

.. math::
    \alpha = A(1), \qquad
    I = \int_0^1 C \, dA = s_b A(1) - (s_b - s_f) \int_0^1 A(u) du

(integration by parts, ``C(u) = s(u)``), so the quadrature only ever sees the smooth, bounded
``A``: Gauss–Legendre with :data:`QUADRATURE_NODES` nodes. A homogeneous segment gives
Lacroute's ``alpha = 1 - (1 - s)^l`` and ``I = s alpha``.

The integrator looks ``(alpha, I / alpha)`` up bilinearly in a table over ``(s_f, s_b)``;
:func:`table` builds it (float64 here, stored as float32). Its grid is uniform in the warped
coordinate ``x = 1 - (1 - s)^(1/3)`` (entries at ``s = 1 - (1 - i / (R - 1))^3``):
``alpha`` has an infinite slope in ``s`` at ``s = 1`` (``d Sigma / ds = sigma``), and the
warp puts entries where that is (a square-root warp leaves 3x the error there). At R = 256
the bilinear table error is <= 1e-4 (mean ~2e-6) for every segment length; a uniform grid in
``s`` is over 10x worse at the same size (tests measure both). numpy only.
"""

from __future__ import annotations

import numpy as np

#: Default table resolution R (entries per axis on the warped grid).
DEFAULT_RESOLUTION = 256

#: Bound on the bilinear lookup error of the default table (alpha and I; tests check it).
TABLE_ERROR = 1e-4

#: Gauss–Legendre nodes of the intensity quadrature (A is smooth; 32 nodes reach ~1e-12).
QUADRATURE_NODES = 32

#: Below this |s_b - s_f| the divided difference of Sigma cancels: use the midpoint sigma
#: instead (its error is sigma'' (s_b - s_f)^2 / 24, < 1e-10 away from s = 1).
DIVIDED_DIFFERENCE_MIN = 1e-5


def cumulative_extinction(s: np.ndarray) -> np.ndarray:
    r""":math:`\Sigma(s) = s + (1 - s) \ln(1 - s)`, with :math:`\Sigma(1) = 1`."""
    s = np.asarray(s, np.float64)
    rest = 1.0 - s
    safe = np.where(rest > 0.0, rest, 1.0)
    return s + np.where(rest > 0.0, rest * np.log(safe), 0.0)


def extinction(s: np.ndarray) -> np.ndarray:
    """``sigma(s) = -ln(1 - s)`` per unit step (``inf`` at ``s = 1``)."""
    with np.errstate(divide="ignore"):
        return -np.log1p(-np.asarray(s, np.float64))


def optical_depth(s_f: np.ndarray, s_end: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Optical depth of a linear stretch from ``s_f`` to ``s_end`` of ``length`` unit steps."""
    s_f, s_end = np.broadcast_arrays(np.asarray(s_f, np.float64), np.asarray(s_end, np.float64))
    delta = s_end - s_f
    far = np.abs(delta) >= DIVIDED_DIFFERENCE_MIN
    divided = (cumulative_extinction(s_end) - cumulative_extinction(s_f)) / np.where(
        far, delta, 1.0)
    with np.errstate(invalid="ignore"):
        mean_sigma = np.where(far, divided, extinction(0.5 * (s_f + s_end)))
        return np.where(length > 0.0, length * mean_sigma, 0.0)


def segment(s_f: np.ndarray, s_b: np.ndarray, length: float,
            nodes: int = QUADRATURE_NODES) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``(alpha, I)`` of linear segments from ``s_f`` to ``s_b`` (values in [0, 1]) of
    ``length`` unit steps (see the module docstring)."""
    s_f = np.clip(np.asarray(s_f, np.float64), 0.0, 1.0)
    s_b = np.clip(np.asarray(s_b, np.float64), 0.0, 1.0)
    alpha = -np.expm1(-optical_depth(s_f, s_b, length))
    x, w = np.polynomial.legendre.leggauss(nodes)
    u, w = 0.5 * (x + 1.0), 0.5 * w
    mean_A = 0.0
    for ui, wi in zip(u, w, strict=True):
        s_u = s_f + (s_b - s_f) * ui
        mean_A = mean_A + wi * -np.expm1(-optical_depth(s_f, s_u, length * ui))
    intensity = s_b * alpha - (s_b - s_f) * mean_A
    return alpha, np.clip(intensity, 0.0, alpha)


#: The table grid is uniform in ``1 - (1 - s)^(1 / WARP_POWER)``.
WARP_POWER = 3


def warp(s: np.ndarray) -> np.ndarray:
    """Table coordinate ``x = 1 - (1 - s)^(1/3)`` in [0, 1] of a value ``s`` in [0, 1]."""
    return 1.0 - np.cbrt(1.0 - np.clip(np.asarray(s, np.float64), 0.0, 1.0))


def table_values(resolution: int) -> np.ndarray:
    """The values ``s`` the table is sampled at: ``1 - (1 - i / (R - 1))^3``."""
    return 1.0 - (1.0 - np.linspace(0.0, 1.0, resolution)) ** WARP_POWER


def table(length: float, resolution: int = DEFAULT_RESOLUTION) -> np.ndarray:
    """``[R, R, 2]`` float64 table of ``(alpha, I / alpha)``, front value on axis 0 and back
    value on axis 1 at :func:`table_values`, for segments of ``length`` unit steps.

    The second entry is the segment's mean emitted colour, a smooth function between ``s_f``
    and ``s_b`` that bilinear interpolation follows closely (``I`` itself inherits alpha's
    curvature); ``I`` is recovered as ``alpha * colour`` after the lookup."""
    s = table_values(resolution)
    alpha, intensity = segment(s[:, None], s[None, :], length)
    opaque = alpha > 0.0
    mean_color = np.where(opaque, intensity / np.where(opaque, alpha, 1.0),
                          0.5 * (s[:, None] + s[None, :]))
    return np.stack([alpha, mean_color], axis=-1)


def lookup(tab: np.ndarray, s_f: np.ndarray, s_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear lookup in a :func:`table` at the warped coordinates (float64 twin of the
    integrator's)."""
    last = tab.shape[0] - 1
    x = warp(s_f) * last
    y = warp(s_b) * last
    i = np.minimum(np.floor(x), last - 1).astype(np.int64)
    j = np.minimum(np.floor(y), last - 1).astype(np.int64)
    fx, fy = (x - i)[..., None], (y - j)[..., None]
    v = ((1 - fx) * (1 - fy) * tab[i, j] + fx * (1 - fy) * tab[i + 1, j]
         + (1 - fx) * fy * tab[i, j + 1] + fx * fy * tab[i + 1, j + 1])
    return v[..., 0], v[..., 0] * v[..., 1]


#: Points of the fine grid on which a transfer function's cumulative extinction is tabulated
#: (its domain, normalized to [0, 1]); trapezoids between them.
TF_CUMULATIVE_POINTS = 8192

#: Sub-intervals of a segment in its emission sum: the colour at each sub-interval's middle
#: times the exact increase of the segment's opacity across it (robust for sharp peaks).
TF_EMISSION_NODES = 256

#: Opacities are clamped below 1 when tabulating -ln(1 - a): an opaque stretch still stops
#: light within 1e-6 of a unit step (sigma = 27.6 per unit step).
TF_OPACITY_MAX = 1.0 - 1e-12


def transfer_table(classify, length: float, resolution: int = DEFAULT_RESOLUTION
                   ) -> np.ndarray:
    """``[R, R, 4]`` table of ``(alpha, mean colour r, g, b)`` for segments of ``length``
    unit steps whose normalized domain value varies linearly from ``s_f`` (axis 0) to ``s_b``
    (axis 1), both on a uniform grid over [0, 1]. ``classify(s) -> (a, C[..., 3])`` is the
    transfer function over the normalized domain. The optical depth is exact for the
    tabulated cumulative extinction; the emission sums the colour against the exact
    increase of the opacity over :data:`TF_EMISSION_NODES` sub-intervals."""
    fine = np.linspace(0.0, 1.0, TF_CUMULATIVE_POINTS)
    sigma = -np.log1p(-np.clip(classify(fine)[0], 0.0, TF_OPACITY_MAX))
    cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (sigma[1:] + sigma[:-1])
                                                  * np.diff(fine))])
    s = np.linspace(0.0, 1.0, resolution)
    edges = np.linspace(0.0, 1.0, TF_EMISSION_NODES + 1)
    middles = 0.5 * (edges[1:] + edges[:-1])
    out = np.zeros((resolution, resolution, 4))
    for i, s_f in enumerate(s):
        delta = s - s_f  # per back value
        flat = np.abs(delta) < 1.0 / TF_CUMULATIVE_POINTS
        # optical depth from the front to the sub-interval edges u, [R, nodes + 1]
        rise = np.interp(s_f + delta[:, None] * edges[None], fine, cumulative) \
            - np.interp(s_f, fine, cumulative)
        depth = length * np.where(flat[:, None], np.interp(s_f, fine, sigma) * edges[None],
                                  rise / np.where(flat, 1.0, delta)[:, None])
        opacity = -np.expm1(-depth)  # A(u) at the sub-interval edges
        colour = classify(s_f + delta[:, None] * middles[None])[1]  # [R, nodes, 3]
        emission = np.sum(colour * np.diff(opacity, axis=1)[..., None], axis=1)
        alpha = opacity[:, -1]
        mean = np.where(alpha[:, None] > 0.0, emission / np.where(alpha > 0.0, alpha, 1.0)
                        [:, None], colour[:, TF_EMISSION_NODES // 2])
        out[i, :, 0] = alpha
        out[i, :, 1:] = np.clip(mean, 0.0, 1.0)
    return out
