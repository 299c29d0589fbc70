r"""The gold standard: the continuous emission–absorption integral of an analytic density.

Lee & Newman compare oversampled renders of the Marschner–Lobb volume with an "analytically
computed" rendering. Here that is the continuous limit of the same optical model: with the
density :math:`\rho` as opacity per unit step ``u`` and as colour,

.. math::  \sigma = -\ln(1 - \rho) / u, \qquad
           I = \int C \sigma \exp\Big(-\int_0^t \sigma\Big) dt, \quad C = \rho,

along each camera ray clipped to the volume's box. This is the N -> infinity limit of
Lacroute-corrected compositing (``1 - (1 - a)^{1/N}`` is ``1 - exp(-sigma u / N)``).

Quadrature: the ray is cut into equal segments of length ``h`` (``substeps`` per unit step),
the density is taken at each segment's midpoint and the segment integrated exactly for that
constant density (``C (1 - (1 - rho)^{h/u})`` of emission, ``(1 - rho)^{h/u}`` of
transmittance). This is second order in ``h``; :func:`gold_intensity` adds one Richardson
step (``I_{h/2} + (I_{h/2} - I_h) / 3``) and returns its own error estimate.

``rho`` reaches 1 on the Marschner–Lobb volume's back face, where ``sigma`` has a logarithmic
singularity. The segment form needs no clamp there (``(1 - 1)^{h/u} = 0`` is exact); an
optional clamp ``rho <= 1 - eps`` exists so that the independence of the result from it can be
shown (``scripts/gold_convergence.py``).

numpy float64 only; no drjit or mitsuba.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .twin.grid import unit_box_interval
from .twin.march import march
from .volumes import marschner_lobb

#: Richardson factor of a second-order method: the error falls by 2^2 when h halves.
SECOND_ORDER_GAIN = 4.0

#: Substeps per unit step of the gold standard every experiment uses (its convergence is
#: measured by scripts/gold_convergence.py).
GOLD_SUBSTEPS = 32

#: Rays per chunk of the vectorized quadrature (bounds memory at ~100 MB).
CHUNK_RAYS = 4096

Density = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
Classify = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _density_is_opacity(rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's optical model: opacity per unit step and colour both equal the density."""
    return rho, rho


def emission_absorption(
    density: Density,
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    unit_step: float,
    substeps: int,
    box: tuple[float, float] = (-1.0, 1.0),
    eps: float = 0.0,
    classify: Classify | None = None,
    t_max: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Segment quadrature of the emission–absorption integral with ``substeps`` segments per
    unit step, over the part of each ray inside the cube ``box^3`` and, given ``t_max`` (a
    surface's distance per ray), in front of it.

    ``density(x, y, z)`` must lie in [0, 1]; ``classify(rho) -> (a, C)`` maps it to opacity
    per unit step and (gray) colour, a transfer function integrated exactly as the density is
    (default ``a = C = rho``). Returns ``(intensity, opacity)`` per ray.
    """
    classify = classify or _density_is_opacity
    origins = np.asarray(origins, np.float64)
    directions = np.asarray(directions, np.float64)
    directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    lo, hi = box
    scale = hi - lo
    t0, t1 = unit_box_interval((origins - lo) / scale, directions / scale)
    t0 = np.maximum(t0, 0.0)
    if t_max is not None:
        t1 = np.minimum(t1, t_max)
    length = np.maximum(t1 - t0, 0.0)
    n_segments = max(int(np.ceil(length.max() / (unit_step / substeps))), 1)
    intensity = np.zeros(len(origins))
    transmittance = np.ones(len(origins))
    for start in range(0, len(origins), CHUNK_RAYS):
        sl = slice(start, start + CHUNK_RAYS)
        h = length[sl] / n_segments  # per ray: exactly n_segments cover the clipped ray
        I = np.zeros_like(h)
        T = np.ones_like(h)
        for m in range(n_segments):
            t = t0[sl] + (m + 0.5) * h
            p = origins[sl] + t[:, None] * directions[sl]
            a, C = classify(np.clip(density(p[:, 0], p[:, 1], p[:, 2]), 0.0, 1.0))
            seg_T = (1.0 - np.clip(a, 0.0, 1.0 - eps)) ** (h / unit_step)
            I += T * C * (1.0 - seg_T)
            T *= seg_T
        intensity[sl] = I
        transmittance[sl] = T
    return intensity, 1.0 - transmittance


def gold_intensity(
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    unit_step: float,
    substeps: int = GOLD_SUBSTEPS,
    density: Density = marschner_lobb,
    eps: float = 0.0,
    classify: Classify | None = None,
    t_max: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Richardson-extrapolated gold intensity and its per-ray error estimate (in front of
    ``t_max`` where given).

    Runs :func:`emission_absorption` at ``substeps // 2`` and ``substeps`` segments per unit
    step; the estimate is ``|I_fine - I_coarse| / 3``, the size of the correction applied.
    """
    kw = dict(unit_step=unit_step, eps=eps, classify=classify, t_max=t_max)
    coarse, _ = emission_absorption(density, origins, directions, substeps=substeps // 2, **kw)
    fine, _ = emission_absorption(density, origins, directions, substeps=substeps, **kw)
    correction = (fine - coarse) / (SECOND_ORDER_GAIN - 1.0)
    return fine + correction, np.abs(correction)


def point_sampled(
    density: Density,
    origins: np.ndarray,
    directions: np.ndarray,
    classify: Classify | None = None,
    **march_options,
) -> np.ndarray:
    """The integrator's sampling and compositing (:func:`mi_opacorr.twin.march`), through
    ``classify`` as :func:`emission_absorption` (default ``a = C = rho``),
    applied to the *analytic* density on [-1, 1]^3: no grid, no reconstruction, so its
    difference from :func:`gold_intensity` is the error of the sampling scheme alone.

    With the default ``sample_offset`` of 1/2, the samples of a ray cover
    ``[u/2, L + u/2]`` as N grows, so ``lacroute`` tends to the gold standard of the density
    shifted by half a unit step; with ``sample_offset = 0`` it tends to the gold standard.
    """
    origins = np.asarray(origins, np.float64)
    directions = np.asarray(directions, np.float64)
    directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    t0, t1 = unit_box_interval((origins + 1.0) / 2.0, directions / 2.0)

    def classified(t):
        p = origins[None] + t[..., None] * directions[None]
        return (classify or _density_is_opacity)(
            np.clip(density(p[..., 0], p[..., 1], p[..., 2]), 0.0, 1.0))

    def opacity_at(t):
        return classified(t)[0]

    if classify is None:  # C = a: the march's gray path (and preintegrated's exact emission)
        return march(opacity_at, t0, t1, **march_options)[0]

    def color_at(t):
        return classified(t)[1][..., None]

    return march(opacity_at, t0, t1, color_at=color_at, **march_options)[0][..., 0]
