"""The Dr.Jit corrections against their float64 numpy twins (mi_opacorr.twin)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import lanes

from mi_opacorr import corrections as C
from mi_opacorr import twin as R

#: float32 evaluation of the same formulas: a few ulps of values in [0, 1].
FLOAT32_ATOL = 2e-6

#: float32 quadratic-fit a' = p a: p is the root of a quadratic whose coefficients carry
#: float32 rounding (~1e-7); at a double root (both samples ~1 - 1e-7) that moves the root by
#: ~sqrt(1e-7) = 3.2e-4. The voxel's composited result stays within FLOAT32_ATOL regardless.
FIT_P_ATOL = 5e-4

#: float32 geometric a' on near-opaque voxels (all samples ~1 - 1e-7): two Newton steps on a
#: stiff product leave p off by up to ~1.5e-3 there (measured); the last sample restores the
#: voxel's transparency, so its composited result still agrees to FLOAT32_ATOL.
GEOMETRIC_ATOL = 3e-3

OVERSAMPLINGS = [1, 2, 3, 5, 8]


def as_floats(stack: np.ndarray) -> list:
    return lanes(stack)


def to_numpy(values: list) -> np.ndarray:
    dr.eval(values)  # one kernel for all outputs
    return np.stack([np.asarray(v, np.float64) for v in values])


def random_voxels(rng, n, count=4096):
    """Random voxels plus the degenerate ones: zeros, ones, a_1 = 0, tiny and ~1 opacities."""
    a = rng.random((n, count))
    a[:, :8] = 0.0                        # all-zero voxels
    a[:, 8:16] = 1.0                      # opaque voxels
    a[0, 16:64] = 0.0                     # zero unit sample, later samples large
    a[:, 64:96] = rng.random((n, 32)) * 1e-6   # nearly transparent
    a[:, 96:128] = 1.0 - rng.random((n, 32)) * 1e-6  # nearly opaque
    return a.astype(np.float32).astype(np.float64)


def test_log1p_expm1_match_numpy(llvm):
    x = np.concatenate([-np.logspace(-30, 0, 200), np.logspace(-30, 0, 200), [0.0, -1.0]])
    x32 = x.astype(np.float32).astype(np.float64)
    got = np.asarray(C.log1p(mi.Float(x32)), np.float64)
    with np.errstate(divide="ignore"):
        want = np.log1p(x32)
    finite = np.isfinite(want)
    np.testing.assert_allclose(got[finite], want[finite], rtol=4e-7, atol=0)
    assert got[~finite][0] == -np.inf
    y = np.concatenate([-np.logspace(-30, 2, 200), np.logspace(-30, 1, 200), [0.0, -np.inf]])
    y32 = y.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(np.asarray(C.expm1(mi.Float(y32)), np.float64), np.expm1(y32),
                               rtol=4e-7, atol=0)


@pytest.mark.parametrize("mode", C.CORRECTIONS)
@pytest.mark.parametrize("n", OVERSAMPLINGS)
def test_corrections_match_reference(llvm, rng, mode, n):
    alphas = random_voxels(rng, n)
    got = to_numpy(C.CORRECTION_FUNCTIONS[mode](as_floats(alphas)))
    want = R.correct(mode, alphas) if n > 1 else R.CORRECTION_FUNCTIONS[mode](alphas)
    assert np.all(np.isfinite(got))
    assert np.all((got >= 0.0) & (got <= 1.0))
    tol = {"newman": FIT_P_ATOL, "geometric": GEOMETRIC_ATOL}.get(mode, FLOAT32_ATOL)
    worst = np.unravel_index(np.argmax(np.abs(got - want)), got.shape)
    assert np.abs(got - want).max() <= tol, f"voxel {worst[1]}: {alphas[:, worst[1]]}"
    # The composited voxel (gray transfer function: C = a) agrees to float32 precision.
    for got_v, want_v in zip(R.composite(alphas, got), R.composite(alphas, want), strict=True):
        assert np.abs(got_v - want_v).max() <= FLOAT32_ATOL


@pytest.mark.parametrize("n", [2, 3, 5, 8, 16])
def test_newman_p_is_the_root_of_the_fitted_quadratic(llvm, rng, n):
    alphas = random_voxels(rng, n)[:, 128:]  # regular voxels: F(0) > 0 > F(1)
    p = np.asarray(C.newman_scale(as_floats(alphas)), np.float64)
    F0 = alphas[0]
    Fh = R.newman_residual(alphas, 0.5)
    F1 = R.newman_residual(alphas, 1.0)
    c0, c1, c2 = R.quadratic_fit(F0, Fh, F1)
    q = c0 + c1 * p + c2 * p * p
    assert np.abs(q).max() < 1e-5
    assert np.all((p >= 0) & (p <= 1))


def test_newman_degenerate_voxels(llvm):
    zero_unit = [mi.Float(0.0), mi.Float(0.9), mi.Float(0.7)]
    assert np.asarray(C.newman_scale(zero_unit))[0] == 0.0  # a_1 = 0 forces p = 0
    all_zero = [mi.Float(0.0)] * 5
    assert np.asarray(C.newman_scale(all_zero))[0] == 0.0  # 0/0 fit: p = 0
    opaque_unit = [mi.Float(1.0), mi.Float(0.2), mi.Float(0.3)]
    assert np.asarray(C.newman_scale(opaque_unit))[0] == 1.0  # F(1) = 0: p = 1
    unit_only = [mi.Float(0.37)]
    assert np.asarray(C.newman_scale(unit_only))[0] == 1.0  # N = 1: the unit render


def test_newman_fit_is_exact_for_two_samples(llvm, rng):
    """For N = 2, F(p) = (1 - p a_1)(1 - p a_2) - (1 - a_1) is itself a quadratic, so the
    paper's fit is exact: p equals the bisection root of F."""
    alphas = random_voxels(rng, 2)
    p = np.asarray(C.newman_scale(as_floats(alphas)), np.float64)
    exact = R.newman_scale_exact(alphas)
    regular = (alphas[0] > 0) & (R.newman_residual(alphas, 1.0) < -1e-3)
    np.testing.assert_allclose(p[regular], exact[regular], atol=FLOAT32_ATOL * 4)


@pytest.mark.parametrize("n", [2, 5, 10])
def test_newman_homogeneous_exact_root_is_lacroute(llvm, n):
    """On homogeneous voxels the exact root of F is Lacroute's a' / a (closed form)."""
    a = np.linspace(0.01, 0.99, 99)
    alphas = np.tile(a, (n, 1))
    np.testing.assert_allclose(R.newman_scale_exact(alphas), -np.expm1(np.log1p(-a) / n) / a,
                               rtol=1e-9)


def test_lacroute_small_opacity_keeps_precision(llvm):
    """The naive float32 form 1 - (1 - a)^(1/N) returns 0 for a < 2^-24; ours keeps a / N."""
    a = np.float32(1e-9)
    got = np.asarray(C.correct_lacroute([mi.Float(a)] * 4)[0], np.float64)[0]
    assert got == pytest.approx(float(a) / 4, rel=1e-6)


def test_twins_use_the_same_iteration_counts():
    assert R.GEOMETRIC_ITERATIONS == C.GEOMETRIC_ITERATIONS >= 1


def test_registered_correction_renders_like_its_builtin_twin(llvm):
    """A correction registered by name is traced like a built-in one."""
    from mi_opacorr.scenes import default_scene

    name = "lacroute_registered_twin"
    C.register_correction(name, C.correct_lacroute)
    try:
        images = {mode: np.asarray(mi.render(mi.load_dict(default_scene(
            resolution=24, correction=mode, oversampling=3)))) for mode in (name, "lacroute")}
        assert np.array_equal(images[name], images["lacroute"])
        with pytest.raises(RuntimeError, match=f"allowed values: .*{name}"):  # via Mitsuba
            mi.load_dict(default_scene(resolution=8, correction="no_such_mode"))
    finally:
        C.CORRECTION_FUNCTIONS.pop(name)


@pytest.mark.parametrize("name", ["lacroute", "preintegrated", "not an identifier", 3])
def test_register_correction_rejects_bad_names(name):
    with pytest.raises(ValueError, match="register_correction"):
        C.register_correction(name, C.correct_lacroute)


def test_register_correction_rejects_non_callables():
    with pytest.raises(TypeError, match="callable"):
        C.register_correction("not_callable", 0.5)
