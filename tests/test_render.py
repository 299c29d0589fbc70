"""Whole renders: closed forms on homogeneous volumes and the float64 numpy reference."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import camera_rays, render, scene_dict, volume_dict

from mi_opacorr import twin as R
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.grid import volume_to_local

#: float32 ray casting vs the float64 reference: positions and weights carry ~1e-7 relative
#: rounding per sample; over <= ~100 composited samples that stays below this (measured: 3e-6).
RENDER_ATOL = 1e-5

#: Homogeneous closed forms involve no interpolation error, only float32 compositing.
CLOSED_FORM_ATOL = 2e-6

MODES = list(CORRECTIONS)
OVERSAMPLINGS = [1, 2, 3, 5, 8]

#: Homogeneous test volume: opacity per voxel and number of voxels crossed along z.
HOMOGENEOUS_ALPHA = 0.3
HOMOGENEOUS_DEPTH = 6


def homogeneous_scene(write_grid, alpha=HOMOGENEOUS_ALPHA, depth=HOMOGENEOUS_DEPTH, **kw):
    """4 x 4 x depth grid of constant value alpha * 255 with voxel spacing 0.5, covering the
    orthographic frame [-1, 1]^2: every pixel's ray crosses exactly `depth` voxels along -z."""
    data = np.full((depth, 4, 4), alpha * 255.0, np.float32)
    spacing = 0.5
    to_world = mi.ScalarTransform4f().translate([-1.0, -1.0, -depth * spacing / 2]).scale(
        [4 * spacing, 4 * spacing, depth * spacing])
    kw.setdefault("termination_threshold", 1.0)
    return mi.load_dict(scene_dict(volume_dict(write_grid(data), to_world), width=8, height=8,
                                   max_value=255.0, **kw))


@pytest.mark.parametrize("offset", [0.5, 0.0])
@pytest.mark.parametrize("n", [1, 5])
def test_homogeneous_closed_forms(jit_variant, write_grid, n, offset):
    a, L = HOMOGENEOUS_ALPHA, HOMOGENEOUS_DEPTH
    color = a  # gray transfer function: C = a
    unit = color * (1.0 - (1.0 - a) ** L)
    results = {mode: render(homogeneous_scene(write_grid, correction=mode, oversampling=n,
                                              sample_offset=offset))
               for mode in MODES}
    assert all(np.all(np.isfinite(img)) for img in results.values())
    if n == 1:
        for mode, img in results.items():
            np.testing.assert_allclose(img[..., 0], unit, atol=CLOSED_FORM_ATOL, err_msg=mode)
            np.testing.assert_allclose(img[..., 3], 1 - (1 - a) ** L, atol=CLOSED_FORM_ATOL)
        return
    np.testing.assert_allclose(results["none"][..., 0], color * (1 - (1 - a) ** (n * L)),
                               atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(results["lacroute"][..., 0], unit, atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(results["exact"][..., 0], unit, atol=CLOSED_FORM_ATOL)
    np.testing.assert_allclose(results["geometric"][..., 0], unit, atol=CLOSED_FORM_ATOL)
    # newman: every voxel's transparency is (1 - p a)^N with the fitted p, so the render is
    # C (1 - (1 - p a)^(N L)) exactly; it differs from the unit render by at most
    # C * L * |F(p_fit)| (each voxel's transparency is off by |F(p_fit)|).
    p_fit = R.newman_scale(np.full((n, 1), a))[0]
    newman = color * (1 - (1 - p_fit * a) ** (n * L))
    np.testing.assert_allclose(results["newman"][..., 0], newman, atol=CLOSED_FORM_ATOL)
    fit_residual = abs(R.newman_residual(np.full((n, 1), a), p_fit)[0])
    assert np.abs(results["newman"][..., 0] - unit).max() <= color * L * fit_residual + 1e-6
    assert fit_residual > 0  # the bound is not vacuous: the fit is inexact for N = 5


def random_volume_scene(write_grid, rng, sensor, **kw):
    data = rng.random((7, 6, 5)).astype(np.float32) * 200.0
    data[2:4, 2:4, :] = 0.0  # zero voxels: exercises newman's a_1 = 0 and all-zero cases
    to_world = mi.ScalarTransform4f().translate([-0.9, -0.8, -0.7]).scale([1.7, 1.5, 1.3])
    kw.setdefault("termination_threshold", 1.0)
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data), to_world), sensor=sensor,
                                    width=12, height=10, origin=(0.4, 0.3, 3.0), **kw))
    return scene, data


def reference_render(scene, data, **kw):
    integrator = scene.integrator()
    origins, directions, shape = camera_rays(scene)
    grid = R.Grid(data, volume_to_local(integrator.volume))
    intensity, opacity = R.render_rays(grid, origins, directions,
                                       unit_step=integrator.unit_step,
                                       max_value=integrator.max_value, **kw)
    return intensity.reshape(shape), opacity.reshape(shape)


@pytest.mark.parametrize("sensor", ["orthographic", "perspective"])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("n", OVERSAMPLINGS)
def test_matches_numpy_reference(jit_variant, write_grid, rng, sensor, mode, n, tmp_path):
    # A second sample offset on half of the cases (alternating by N) keeps the count down.
    offset = 0.5 if n % 2 else 0.0
    scene, data = random_volume_scene(write_grid, rng, sensor, correction=mode, oversampling=n,
                                      sample_offset=offset)
    img = render(scene)
    want_i, want_a = reference_render(scene, data, correction=mode, oversampling=n,
                                      sample_offset=offset)
    assert (want_a > 0).mean() > 0.3  # the volume covers a good part of the image
    err = np.abs(img[..., 0] - want_i)
    if err.max() > RENDER_ATOL:
        np.save(tmp_path / "render.npy", img)
        where = np.unravel_index(err.argmax(), err.shape)
        pytest.fail(f"max |I - I_ref| = {err.max():.3g} at pixel {where}; image in {tmp_path}")
    np.testing.assert_allclose(img[..., 1], img[..., 0])  # gray
    np.testing.assert_allclose(img[..., 3], want_a, atol=RENDER_ATOL)


def test_rotated_volume_matches_reference(llvm, write_grid, rng):
    data = rng.random((6, 5, 4)).astype(np.float32) * 255.0
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    to_world = (mi.ScalarTransform4f().rotate(axis.tolist(), 35.0)
                .translate([-0.6, -0.5, -0.4]).scale([1.2, 1.0, 0.8]))
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data), to_world), width=12,
                                    height=12, correction="lacroute", oversampling=3,
                                    termination_threshold=1.0))
    img = render(scene)
    want_i, _ = reference_render(scene, data, correction="lacroute", oversampling=3)
    # The rotated transform is read from Mitsuba's printed matrix (6 significant digits).
    assert np.abs(img[..., 0] - want_i).max() < 1e-4
    assert want_i.max() > 0.1


def test_early_termination_bounded_by_residual(llvm, write_grid, rng):
    threshold = 0.9
    scene, data = random_volume_scene(write_grid, rng, "orthographic", correction="lacroute",
                                      oversampling=3, termination_threshold=threshold)
    full, _ = reference_render(scene, data, correction="lacroute", oversampling=3)
    img = render(scene)
    early_i, early_a = reference_render(scene, data, correction="lacroute", oversampling=3,
                                        termination_threshold=threshold)
    np.testing.assert_allclose(img[..., 0], early_i, atol=RENDER_ATOL)
    # What termination drops is at most the remaining transmittance (C <= 1).
    dropped = full - img[..., 0]
    assert np.all(dropped >= -RENDER_ATOL)
    assert np.all(dropped <= 1.0 - img[..., 3] + RENDER_ATOL)
    assert (early_a >= threshold).any() and dropped.max() > 1e-4  # termination happened


def test_symbolic_and_evaluated_loops_agree(llvm, write_grid, rng):
    scene, _ = random_volume_scene(write_grid, rng, "perspective", correction="newman",
                                   oversampling=3)
    symbolic = render(scene)
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, False):
        evaluated = render(scene)
    np.testing.assert_allclose(evaluated, symbolic, atol=1e-6)


def test_scalar_variant_matches_reference(scalar, write_grid, rng):
    scene, data = random_volume_scene(write_grid, rng, "orthographic", correction="newman",
                                      oversampling=2)
    img = render(scene)
    want_i, want_a = reference_render(scene, data, correction="newman", oversampling=2)
    # scalar variants compute in double precision (Python floats) where they can.
    np.testing.assert_allclose(img[..., 0], want_i, atol=RENDER_ATOL)
    np.testing.assert_allclose(img[..., 3], want_a, atol=RENDER_ATOL)


def test_all_zero_volume_renders_black(llvm, write_grid):
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(np.zeros((4, 4, 4)))),
                                    correction="newman", oversampling=5))
    img = render(scene)
    assert np.all(img == 0.0)
    assert scene.integrator().max_value == 1.0
