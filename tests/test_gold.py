"""The gold standard: closed forms, convergence under refinement, and its N -> infinity link
to Lacroute-corrected compositing."""

from __future__ import annotations

import numpy as np
import pytest

from mi_opacorr.gold import emission_absorption, gold_intensity, point_sampled
from mi_opacorr.volumes import marschner_lobb

UNIT_STEP = 2.0 / 64  # one voxel of the 64^3 grid on [-1, 1]^3
#: Rays along -z through [-1, 1]^3 (length 2 = 64 unit steps).
AXIS_LENGTH_STEPS = 64


def axis_rays(n=16):
    c = -1.0 + (np.arange(n) + 0.5) * 2.0 / n
    x, y = np.meshgrid(c, c)
    origins = np.stack([x.ravel(), y.ravel(), np.full(n * n, 3.0)], axis=1)
    return origins, np.tile([0.0, 0.0, -1.0], (n * n, 1))


@pytest.mark.parametrize("rho", [0.0, 0.01, 0.3, 0.999, 1.0])
def test_constant_density_closed_form(rho):
    origins, directions = axis_rays(4)
    got, opacity = emission_absorption(lambda x, y, z: np.full_like(x, rho), origins,
                                       directions, unit_step=UNIT_STEP, substeps=3)
    want = rho * (1.0 - (1.0 - rho) ** AXIS_LENGTH_STEPS)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(opacity, 1.0 - (1.0 - rho) ** AXIS_LENGTH_STEPS, rtol=1e-12)


def test_linear_density_semi_analytic():
    """rho = a + b s along the ray (s = distance travelled). With w = 1 - rho the optical
    depth is closed form, tau(s) = [w ln w - w]_{w(0)}^{w(s)} / (b u), and integrating by
    parts, I = rho(0) - rho(L) T(L) + b int_0^L T ds; the last integral by 200-point
    Gauss-Legendre (independent of the segment quadrature under test)."""
    a, b, length = 0.05, 0.4, 2.0  # rho from 0.05 to 0.85 over the cube

    def tau(s):
        w0, w = 1.0 - a, 1.0 - a - b * s
        return ((w * np.log(w) - w) - (w0 * np.log(w0) - w0)) / (b * UNIT_STEP)

    nodes, weights = np.polynomial.legendre.leggauss(200)
    s = 0.5 * length * (nodes + 1.0)
    integral_T = 0.5 * length * np.sum(weights * np.exp(-tau(s)))
    want = a - (a + b * length) * np.exp(-tau(length)) + b * integral_T
    origins, directions = axis_rays(2)
    got, _ = gold_intensity(origins, directions, unit_step=UNIT_STEP, substeps=32,
                            density=lambda x, y, z: a + b * (1.0 - z))
    np.testing.assert_allclose(got, want, rtol=1e-9)


def test_marschner_lobb_converges_at_second_order():
    origins, directions = axis_rays(16)
    runs = [emission_absorption(marschner_lobb, origins, directions, unit_step=UNIT_STEP,
                                substeps=m)[0] for m in (4, 8, 16)]
    first, second = np.abs(runs[1] - runs[0]).mean(), np.abs(runs[2] - runs[1]).mean()
    assert 3.5 < first / second < 4.5  # halving h divides the change by ~4
    gold, estimate = gold_intensity(origins, directions, unit_step=UNIT_STEP, substeps=16)
    assert estimate.max() < 1e-6
    assert np.abs(gold - runs[2]).max() < 2e-6


def test_gold_is_the_limit_of_lacroute_compositing():
    """Lacroute compositing of point samples converges to the continuous integral as N grows.

    The integrator's samples of unit step k sit at (k + 1/2 + j/N) u (the first is the unit
    sample at the voxel centre), so as N grows they cover [u/2, L + u/2]: the limit is the
    gold standard of the density shifted by half a unit step. The error falls as 1/N.
    """
    origins, directions = axis_rays(8)
    shifted, _ = gold_intensity(origins, directions, unit_step=UNIT_STEP, substeps=32,
                                density=lambda x, y, z: marschner_lobb(x, y, z - UNIT_STEP / 2))
    errors = [np.abs(point_sampled(marschner_lobb, origins, directions, unit_step=UNIT_STEP,
                                   oversampling=n, correction="lacroute") - shifted).mean()
              for n in (4, 16, 64)]
    assert 3.0 < errors[0] / errors[1] < 5.0 and 3.0 < errors[1] / errors[2] < 5.0  # 1/N
    assert errors[2] < 1e-4
