"""The candidate corrections of scripts/per_voxel_study.py (issue #8) do what the study says:
Lacroute's voxel transparency exactly, opacities in [0, 1], homogeneous voxels as lacroute."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import lanes

from mi_opacorr import corrections as C
from mi_opacorr import twin as R

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "per_voxel_study.py"

#: float32 voxel transparency against float64 (a few ulps of values in [0, 1]).
TRANSPARENCY_ATOL = 2e-6


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("per_voxel_study", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def voxels(rng, n: int) -> np.ndarray:
    a = rng.random((n, 2048))
    a[:, :16] = 0.0
    a[:, 16:32] = 1.0
    a[0, 32:64] = 0.0
    a[:, 64:96] = rng.random((n, 32)) * 1e-6
    a[:, 96:128] = 1.0 - rng.random((n, 32)) * 1e-6
    a[:, 128:160] = np.linspace(0.0, 1.0, n)[:, None]
    return a.astype(np.float32).astype(np.float64)


def run(function, stack: np.ndarray) -> np.ndarray:
    out = function(lanes(stack))
    dr.eval(out)
    return np.stack([np.asarray(v, np.float64) for v in out])


def test_taylor_opacity_bounds_lacroute_from_below(llvm, study):
    x = np.concatenate([np.logspace(-8, 1.3, 4000), [0.0]]).astype(np.float32)
    w = np.asarray(study.taylor_opacity(mi.Float(x)), np.float64)
    exact = -np.expm1(-x.astype(np.float64))
    assert np.all(w <= exact * (1 + 1e-6) + 1e-12)
    assert np.all(np.diff(w[:-1]) >= 0.0)
    small = x[:-1] <= 1.04  # x = -ln(1 - a)/N for N = 16, a < 1 - 2^-24
    np.testing.assert_allclose(w[:-1][small], exact[:-1][small], rtol=1e-4)


@pytest.mark.parametrize("name", ["extinction_scaled", "taylor_scaled", "taylor_split",
                                  "taylor_split_fast"])
@pytest.mark.parametrize("n", [2, 3, 5, 16])
def test_candidates_keep_lacroute_voxel_transparency(llvm, rng, study, name, n):
    a = voxels(rng, n)
    got = run(getattr(study, name), a)
    assert np.all(np.isfinite(got)) and np.all((got >= 0.0) & (got <= 1.0))
    with np.errstate(divide="ignore"):
        target = np.prod(1.0 - a, axis=0) ** (1.0 / n)
    np.testing.assert_allclose(np.prod(1.0 - got, axis=0), target, atol=TRANSPARENCY_ATOL)
    # homogeneous voxels composite as lacroute (only the split inside a voxel may differ)
    h = np.tile(np.linspace(0.0, 1.0, 101), (n, 1))
    for got_v, want_v in zip(R.composite(h, run(getattr(study, name), h)),
                             R.composite(h, R.correct_lacroute(h)), strict=True):
        assert np.abs(got_v - want_v).max() <= TRANSPARENCY_ATOL


def test_taylor_split_is_lacroute_to_the_split_error(llvm, rng, study):
    """The split's weights are Lacroute's own per-sample opacities up to x^6/5040."""
    a = rng.random((5, 4096)) * 0.9
    np.testing.assert_allclose(run(study.taylor_split, a)[:-1],
                               run(C.correct_lacroute_precise, a)[:-1], rtol=1e-4, atol=1e-7)
