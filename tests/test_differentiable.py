"""Differentiable rendering: reverse and forward mode against central finite differences.

Each check differentiates ``loss = sum(w * image)`` (fixed random weights ``w`` over R, G, B
and the opacity AOV) along a random direction ``v`` of one parameter: reverse mode gives
``grad . v``, forward mode ``d loss / d v``, finite differences
``(loss(x + h v) - loss(x - h v)) / 2h``. Rays hit deterministic pixel centres (stratified,
non-jittered sampler) and early termination is off, so the loss is smooth in the parameters
away from the clip at full opacity and from zero data (the volumes stay in 20..200 of 255).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import scene_dict, volume_dict

#: Central-difference steps: data units (of 255) and transfer coefficients.
DATA_STEP = 0.5
COEFFICIENT_STEP = 0.01

#: AD against central differences, relative to |FD|: float32 renders (loss ~ 1 summed over
#: 224 values, rounding ~1e-7 / h) and the O(h^2) truncation; measured <= 7e-5 (gray) and
#: 2e-4 (shaded, whose normals are far more curved in the data).
GRADIENT_RTOL = 1e-3

#: ``preintegrated``: the bilinear table is piecewise linear in its warped coordinates, so a
#: finite step crosses cells whose slopes differ; measured 1.6e-3.
PREINTEGRATED_RTOL = 1e-2

#: Forward and reverse mode compute the same sums in another order: float32 rounding.
MODES_AGREE_RTOL = 1e-5

WIDTH, HEIGHT = 8, 7

#: The seed of conftest's ``rng`` fixture (to rebuild the same volume).
RNG_SEED = 20261213


def make_scene(write_grid, rng, transfer="gray", **kw):
    data = (20.0 + 180.0 * rng.random((5, 6, 7))).astype(np.float32)
    kw.setdefault("max_value", 255.0)
    d = scene_dict(volume_dict(write_grid(data), mi.ScalarTransform4f().translate([-0.5] * 3)),
                   sensor="perspective", width=WIDTH, height=HEIGHT, origin=(0.3, 0.4, 3.0),
                   termination_threshold=1.0, transfer=transfer, **kw)
    if transfer == "shaded":
        d["light"] = {"type": "directional", "direction": [0.3, -0.5, -1.0]}
    return mi.load_dict(d)


def as_param(like, values: np.ndarray):
    """``values`` (float64, flat) in the type of the parameter ``like``."""
    if isinstance(like, mi.TensorXf):
        return mi.TensorXf(values.astype(np.float32).reshape(like.shape))
    if isinstance(like, mi.Color3f):
        return mi.Color3f(*(float(c) for c in values))
    return mi.Float(float(values[0]))


def check_derivatives(scene, name: str, step: float, rng, rtol: float) -> None:
    params = mi.traverse(scene)
    key = f"integrator.{name}"
    x = np.array(params[key], np.float64).ravel()
    v = rng.standard_normal(x.shape)
    weights = mi.TensorXf(rng.random((HEIGHT, WIDTH, 4)).astype(np.float32))

    def loss(image):
        return dr.sum(image * weights, axis=None)

    def loss_at(values) -> float:
        params[key] = as_param(params[key], values)
        params.update()
        with dr.suspend_grad():
            return float(np.array(loss(mi.render(scene))).ravel()[0])

    finite_difference = (loss_at(x + step * v) - loss_at(x - step * v)) / (2.0 * step)

    params[key] = as_param(params[key], x)
    dr.enable_grad(params[key])
    params.update()
    dr.backward(loss(mi.render(scene, params)))
    reverse = float(np.array(dr.grad(params[key]), np.float64).ravel() @ v)

    dr.set_grad(params[key], as_param(params[key], v))
    forward = float(np.sum(np.array(dr.forward_to(mi.render(scene, params)), np.float64)
                           * np.array(weights)))
    assert abs(finite_difference) > 1e-4  # the direction does change the image
    assert reverse == pytest.approx(finite_difference, rel=rtol)
    assert forward == pytest.approx(reverse, rel=MODES_AGREE_RTOL)


@pytest.mark.parametrize(("mode", "n"), [
    ("none", 3), ("lacroute", 1), ("lacroute", 3), ("newman", 3), ("newman", 5), ("exact", 3),
    ("geometric", 3), ("preintegrated", 1), ("preintegrated", 2),
])
def test_volume_gradient_matches_finite_differences(llvm, write_grid, rng, mode, n):
    scene = make_scene(write_grid, rng, correction=mode, oversampling=n)
    rtol = PREINTEGRATED_RTOL if mode == "preintegrated" else GRADIENT_RTOL
    check_derivatives(scene, "volume.data", DATA_STEP, rng, rtol)


@pytest.mark.parametrize("mode", ["lacroute", "newman"])
def test_max_value_gradient_matches_finite_differences(llvm, write_grid, rng, mode):
    scene = make_scene(write_grid, rng, correction=mode, oversampling=3)
    check_derivatives(scene, "max_value", DATA_STEP, rng, GRADIENT_RTOL)


@pytest.mark.parametrize("gradient", ["grid", "sample"])
def test_shaded_volume_gradient_matches_finite_differences(llvm, write_grid, rng, gradient):
    """Through the normals too: the grid scheme's per-voxel gradients are rebuilt with AD."""
    scene = make_scene(write_grid, rng, transfer="shaded", gradient=gradient,
                       correction="newman", oversampling=2)
    check_derivatives(scene, "volume.data", 0.1, rng, GRADIENT_RTOL)


@pytest.mark.parametrize("name", ["ambient", "diffuse", "specular", "base_color"])
def test_shading_coefficient_gradients_match_finite_differences(llvm, write_grid, rng, name):
    scene = make_scene(write_grid, rng, transfer="shaded", correction="lacroute",
                       oversampling=2)
    check_derivatives(scene, name, COEFFICIENT_STEP, rng, GRADIENT_RTOL)


def test_primal_is_unchanged_by_differentiation(llvm, write_grid, rng):
    scene = make_scene(write_grid, rng, correction="newman", oversampling=3)
    plain = np.array(mi.render(scene))
    params = mi.traverse(scene)
    dr.enable_grad(params["integrator.volume.data"])
    params.update()
    attached = mi.render(scene, params)
    assert dr.grad_enabled(attached)
    np.testing.assert_array_equal(np.array(dr.detach(attached)), plain)


def test_traversed_parameters_drive_the_primal(llvm, write_grid, rng):
    """Writing ``max_value`` or a coefficient through mi.traverse renders like a scene loaded
    with that value; bad values are refused with the parameter's name."""
    scene = make_scene(write_grid, rng, transfer="shaded", correction="lacroute",
                       oversampling=2)
    params = mi.traverse(scene)
    params["integrator.max_value"] = mi.Float(200.0)
    params["integrator.diffuse"] = mi.Float(0.5)
    params.update()
    fresh = make_scene(write_grid, np.random.default_rng(RNG_SEED), transfer="shaded",
                       correction="lacroute", oversampling=2, max_value=200.0, diffuse=0.5)
    np.testing.assert_allclose(np.array(mi.render(scene)), np.array(mi.render(fresh)),
                               atol=1e-6)
    params["integrator.max_value"] = mi.Float(-1.0)
    with pytest.raises(ValueError, match="max_value"):
        params.update()


@pytest.mark.parametrize(("mode", "n"), [("lacroute", 3), ("preintegrated", 2), ("newman", 3),
                                         ("exact", 3)])
def test_gradients_are_finite_at_full_opacity(llvm, write_grid, rng, mode, n):
    """Lacroute's ``1 - (1 - a)^(1/N)`` and the table's warp have infinite slopes at a = 1:
    the differential passes take them at DIFFERENTIAL_A_MAX, so no NaN or Inf reaches the
    gradients of a volume with saturated voxels (and of zero voxels)."""
    data = (255.0 * rng.random((5, 6, 7))).astype(np.float32)
    data[1:3, 2:5, 1:6] = 255.0
    data[3, :, :] = 0.0
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data), mi.ScalarTransform4f()
                                                .translate([-0.5] * 3)),
                                    sensor="perspective", width=WIDTH, height=HEIGHT,
                                    origin=(0.3, 0.4, 3.0), max_value=255.0,
                                    correction=mode, oversampling=n))
    params = mi.traverse(scene)
    dr.enable_grad(params["integrator.volume.data"], params["integrator.max_value"])
    params.update()
    dr.backward(dr.sum(mi.render(scene, params), axis=None))
    grad = np.array(dr.grad(params["integrator.volume.data"]))
    assert np.isfinite(grad).all() and np.abs(grad).max() > 0.0
    assert np.isfinite(np.array(dr.grad(params["integrator.max_value"]))).all()
