"""Light through the volume (mi_opacorr.light_paths): the volume's shadow on a diffuse floor
against the closed form of a constant slab, the volume in a perfect mirror against the
direct render of the mirrored rays, the composite kept on request, kernels unchanged where
the scene has no shapes."""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import pytest
from helpers import march_kernel, scene_dict, volume_dict

#: The slab: constant opacity per unit step, DELTA a voxel (and the unit step), 4 voxels
#: thick, its underside at z = 1 and x from 0.5 on (so vertical rays at |x| <= 0.3 miss it).
SLAB_OPACITY = 0.3
DELTA = 0.1
SLAB_VOXELS = (45, 20, 4)  # x, y, z
SLAB_ORIGIN = (0.5, -1.0, 1.0)

#: The directional light: its angle from the zenith, its irradiance; the floor's albedo.
LIGHT_ANGLE = math.radians(60.0)
IRRADIANCE = 2.0
ALBEDO = 0.5

#: Black emission: only the slab's opacity shows (its own light seen in the floor would
#: otherwise add a random term to the closed form).
BLACK = "0 0 0 0 1 0 0 0"


def slab_to_world():
    return mi.ScalarTransform4f().translate(list(SLAB_ORIGIN)).scale(
        [n * DELTA for n in SLAB_VOXELS])


def floor(bsdf: dict) -> dict:
    return {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(10.0), "bsdf": bsdf}


def slab_scene(write_grid, data, shapes: dict, **integrator) -> mi.Scene:
    toward_light = [math.sin(LIGHT_ANGLE), 0.0, math.cos(LIGHT_ANGLE)]
    d = scene_dict(volume_dict(write_grid(data), slab_to_world()), width=8, height=8,
                   max_value=1.0, termination_threshold=1.0, **integrator)
    d["sun"] = {"type": "directional", "direction": [-c for c in toward_light],
                "irradiance": {"type": "rgb", "value": IRRADIANCE}}
    d.update(shapes)
    return mi.load_dict(d)


def sample(scene: mi.Scene, origins: np.ndarray, directions: np.ndarray) -> tuple:
    """``(L.x, opacity AOV)`` of the scene's integrator for the given rays."""
    width = len(origins)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, width)
    ray = mi.Ray3f(mi.Point3f(*origins.T), mi.Vector3f(*directions.T))
    L, _, aovs = scene.integrator().sample(scene, sampler, ray, None, mi.Bool(True))
    return np.array(L.x, np.float64), np.array(aovs[0], np.float64)


def floor_rays(n: int = 7) -> tuple:
    """Vertical rays down onto the floor at |x|, |y| <= 0.3 (they miss the slab)."""
    x, y = np.meshgrid(np.linspace(-0.3, 0.3, n), np.linspace(-0.3, 0.3, n))
    origins = np.stack([x.ravel(), y.ravel(), np.full(x.size, 3.0)], axis=1)
    return origins, np.tile([0.0, 0.0, -1.0], (x.size, 1))


def unshadowed() -> float:
    return ALBEDO / math.pi * IRRADIANCE * math.cos(LIGHT_ANGLE)


@pytest.mark.parametrize(("mode", "n"), [("lacroute", 1), ("lacroute", 2), ("lacroute", 5),
                                         ("none", 2)])
def test_slab_shadow_on_a_diffuse_floor(llvm, write_grid, mode, n):
    """(rho / pi) E cos(theta) (1 - a)^(L / (DELTA cos theta)): Lacroute's correction keeps
    the per-unit-step opacity at every N, ``none`` raises the exponent N-fold."""
    data = np.full(SLAB_VOXELS[::-1], SLAB_OPACITY, np.float32)
    scene = slab_scene(write_grid, data, {"floor": floor({"type": "diffuse",
                                                          "reflectance": {"type": "rgb",
                                                                          "value": ALBEDO}})},
                       correction=mode, oversampling=n, color_points=BLACK,
                       nested={"type": "path", "max_depth": 2})
    L, A = sample(scene, *floor_rays())
    steps = SLAB_VOXELS[2] / math.cos(LIGHT_ANGLE)  # unit steps along the shadow ray: 8
    exponent = steps * (n if mode == "none" else 1)
    want = unshadowed() * (1.0 - SLAB_OPACITY) ** exponent
    np.testing.assert_allclose(L, want, rtol=2e-5)
    np.testing.assert_allclose(A, 1.0)  # the camera sees the floor


def test_composite_casts_no_shadow(llvm, write_grid):
    data = np.full(SLAB_VOXELS[::-1], SLAB_OPACITY, np.float32)
    scene = slab_scene(write_grid, data, {"floor": floor({"type": "diffuse", "reflectance": {
        "type": "rgb", "value": ALBEDO}})}, correction="lacroute", oversampling=2,
        color_points=BLACK, scene_light="composite", nested={"type": "path", "max_depth": 2})
    L, _ = sample(scene, *floor_rays())
    np.testing.assert_allclose(L, unshadowed(), rtol=2e-5)


def spawned_origins(scene: mi.Scene, origins: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Where Mitsuba starts the rays leaving the surfaces hit from ``origins`` along ``d``
    (a hit point moved off the surface along its normal, against self-intersection: a
    parallel ray, not the same line)."""
    ray = mi.Ray3f(mi.Point3f(*origins.T), mi.Vector3f(*np.tile(d, (len(origins), 1)).T))
    si = scene.ray_intersect(ray)
    return np.array(si.spawn_ray(si.n).o, np.float64).T


def test_volume_in_a_perfect_mirror(llvm, write_grid, rng):
    """A mirror floor shows the direct render of the mirrored rays from its hit points."""
    data = (rng.random(SLAB_VOXELS[::-1]) * 0.8 + 0.1).astype(np.float32)
    path = write_grid(data)
    common = dict(correction="lacroute", oversampling=2, max_value=1.0,
                  termination_threshold=1.0)
    mirror = {"type": "conductor", "material": "none"}
    with_mirror = mi.load_dict({**scene_dict(volume_dict(path, slab_to_world()), **common,
                                             nested={"type": "path", "max_depth": 3}),
                                "floor": floor(mirror)})
    alone = mi.load_dict(scene_dict(volume_dict(path, slab_to_world()), **common))
    x, y = np.meshgrid(np.linspace(-0.3, 0.2, 6), np.linspace(-0.5, 0.5, 5))
    hits = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    d = np.array([0.6, 0.0, -0.8])  # the camera segment misses the slab, the mirrored meets it
    L, A = sample(with_mirror, hits - 3.0 * d, np.tile(d, (len(hits), 1)))
    want, _ = sample(alone, spawned_origins(with_mirror, hits - 3.0 * d, d),
                     np.tile(d * [1.0, 1.0, -1.0], (len(hits), 1)))
    assert want.min() > 0.05  # every mirrored ray crosses the slab
    np.testing.assert_allclose(L, want, atol=1e-5)
    np.testing.assert_allclose(A, 1.0)


def test_scene_without_shapes_traces_the_same_kernel(llvm, write_grid, rng):
    data = rng.random((5, 6, 7)).astype(np.float32)
    kernels = [march_kernel(mi.load_dict(scene_dict(volume_dict(write_grid(data)),
                                                    scene_light=mode)))
               for mode in ("paths", "composite")]
    assert kernels[0]["hash"] == kernels[1]["hash"]


#: An area light above the slab's edge: the floor at the origin sees it partly through the
#: slab (its rays cross the underside or the side face: the penumbra of a soft shadow).
AREA_CENTRE, AREA_HALF, AREA_RADIANCE = (1.5, 0.0, 3.0), 0.5, 4.0
AREA_LANES = 1 << 16
QUADRATURE = 160


def area_light() -> dict:
    return {"type": "rectangle", "emitter": {"type": "area", "radiance": {
        "type": "rgb", "value": AREA_RADIANCE}},
        "to_world": mi.ScalarTransform4f().translate(list(AREA_CENTRE)).scale(AREA_HALF)
        @ mi.ScalarTransform4f().rotate([1, 0, 0], 180.0)}  # facing down


def twin_area_shadow(opacity: float = SLAB_OPACITY) -> float:
    """The floor's radiance at the origin, (rho / pi) int L_e cos cos' / r^2 T dA, by the
    midpoint rule over the light, T from the float64 twin's march toward each point."""
    from mi_opacorr.twin.march import transmittance_toward
    u = (np.arange(QUADRATURE) + 0.5) / QUADRATURE * 2.0 - 1.0
    x, y = np.meshgrid(AREA_CENTRE[0] + AREA_HALF * u, AREA_CENTRE[1] + AREA_HALF * u)
    points = np.stack([x.ravel(), y.ravel(), np.full(x.size, AREA_CENTRE[2])], axis=1)
    r = np.linalg.norm(points, axis=1)
    w = points / r[:, None]
    # the slab in its local [0, 1]^3 frame: x' = (x - x0) / size
    size = np.array([n * DELTA for n in SLAB_VOXELS])
    o_local = (np.zeros(3) - SLAB_ORIGIN) / size
    T = transmittance_toward(np.tile(o_local, (len(w), 1)), w / size, r, DELTA, 1.0,
                             lambda p: np.full(len(p), opacity))
    cos_floor = cos_light = w[:, 2]
    dA = (2.0 * AREA_HALF / QUADRATURE) ** 2
    return float(ALBEDO / math.pi * AREA_RADIANCE
                 * np.sum(cos_floor * cos_light / r**2 * T) * dA)


def test_area_light_shadow_against_the_twin(llvm, write_grid):
    data = np.full(SLAB_VOXELS[::-1], SLAB_OPACITY, np.float32)
    scene = slab_scene(write_grid, data, {
        "floor": floor({"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}}),
        "light": area_light()}, correction="lacroute", oversampling=2, color_points=BLACK,
        nested={"type": "path", "max_depth": 2})
    origins = np.tile([0.0, 0.0, 3.0], (AREA_LANES, 1))
    directions = np.tile([0.0, 0.0, -1.0], (AREA_LANES, 1))
    L, _ = sample(scene, origins, directions)
    sun = unshadowed() * (1.0 - SLAB_OPACITY) ** 8  # the slab scene's own directional light
    estimate, error = L.mean() - sun, L.std(ddof=1) / math.sqrt(L.size)
    want, without = twin_area_shadow(), twin_area_shadow(0.0)
    assert abs(estimate - want) < 3.0 * error + 1e-4 * want
    assert without - want > 10.0 * error  # the test tells the penumbra from no shadow


#: Finite differences of the floor's shadow: a central step in the data (normalized by
#: max_value = 1) and in max_value; their O(step^2) error and float32 sums stay below this.
SHADOW_FD_STEP = 1e-2
SHADOW_GRADIENT_RTOL = 2e-3


@pytest.mark.parametrize("name", ["volume.data", "max_value", "opacity_values"])
def test_shadow_gradient_matches_finite_differences(llvm, write_grid, rng, name):
    """A random slab over the floor in the sun: the camera sees part of it directly and the
    rest of the image through its shadow, so the derivatives come from the camera segments
    and the shadow rays' transmittance (forward, reverse and finite differences agree)."""
    import drjit as dr
    data = (rng.random(SLAB_VOXELS[::-1]) * 0.5 + 0.1).astype(np.float32)
    tf = {"opacity_points": "0 0.05 0.5 0.3 1 0.6"} if name == "opacity_values" else {}
    scene = slab_scene(write_grid, data, {"floor": floor({"type": "diffuse", "reflectance": {
        "type": "rgb", "value": ALBEDO}})}, correction="lacroute", oversampling=2,
        color_points=BLACK, nested={"type": "path", "max_depth": 2}, **tf)
    params = mi.traverse(scene)
    key = f"integrator.{name}"
    x = np.array(params[key], np.float64).ravel()
    v = rng.standard_normal(x.shape)
    weights = mi.TensorXf(rng.random((8, 8, 4)).astype(np.float32))
    as_param = type(params[key])

    def set_to(values):
        params[key] = as_param(np.asarray(values, np.float32).reshape(
            np.array(params[key]).shape))
        params.update()

    def loss(image):
        return dr.sum(image * weights, axis=None)

    def loss_at(values) -> float:
        set_to(values)
        with dr.suspend_grad():
            return float(np.array(loss(mi.render(scene))).ravel()[0])

    finite = (loss_at(x + SHADOW_FD_STEP * v) - loss_at(x - SHADOW_FD_STEP * v)) / (
        2.0 * SHADOW_FD_STEP)
    set_to(x)
    dr.enable_grad(params[key])
    params.update()
    dr.backward(loss(mi.render(scene, params)))
    reverse = float(np.array(dr.grad(params[key]), np.float64).ravel() @ v)
    dr.set_grad(params[key], as_param(np.asarray(v, np.float32).reshape(
        np.array(params[key]).shape)))
    forward = float(np.sum(np.array(dr.forward_to(mi.render(scene, params)), np.float64)
                           * np.array(weights)))
    assert abs(finite) > 1e-3
    assert reverse == pytest.approx(finite, rel=SHADOW_GRADIENT_RTOL)
    assert forward == pytest.approx(reverse, rel=1e-4)


def test_mis_weight_is_finite_where_a_density_overflows(llvm):
    """A grazing direction toward an area light has an infinite density: the weight is 0
    there, as prb.py's (a NaN would blot out the pixel's filter footprint)."""
    from mi_opacorr.light_paths import mis_weight
    w = np.array(mis_weight(mi.Float([math.inf, 2.0, 0.0, 3.0]), mi.Float([1.0, 2.0, 1.0, 0.0])))
    np.testing.assert_allclose(w, [0.0, 0.5, 0.0, 1.0])
