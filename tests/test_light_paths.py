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
