"""The shaded transfer function: gradients against analytic ones, the Blinn–Phong numerics
against their numpy twin, whole shaded renders against the float64 reference, closed forms,
trace-time specialization and errors."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import camera_rays, kernel_ir, march_kernel, render, scene_dict, volume_dict

from mi_opacorr import grid, shading
from mi_opacorr import twin as R
from mi_opacorr.grid import volume_to_local

#: float32 vs float64 on gradients of O(1..100) data per voxel: relative rounding ~1e-6.
GRADIENT_RTOL = 1e-5

#: The sample scheme differences two interpolated values: each carries ~1 ulp of |D|, so its
#: error is ~ 2 ulp(|D|) / (2 step) per voxel, times the voxels per world unit (few ulps
#: margin for the interpolation's own rounding).
CANCELLATION_ULPS = 8


def cancellation_atol(data: np.ndarray, to_world) -> float:
    extent = np.abs(np.diag(np.array(to_world.matrix, np.float64))[:3])
    voxels_per_unit = (np.array(data.shape[::-1]) / extent).max()
    return CANCELLATION_ULPS * 2.0**-24 * np.abs(data).max() * voxels_per_unit

#: float32 shaded render vs the float64 reference: as for gray renders (see test_render),
#: with normalization and a power of 20 on top (measured: <= 4e-6).
SHADED_ATOL = 2e-5



def anisotropic() -> mi.ScalarTransform4f:
    """An off-centre box for the volume whose voxel spacings differ per axis."""
    return mi.ScalarTransform4f().translate([-0.9, -0.8, -0.7]).scale([1.7, 1.1, 1.3])


#: Mean image difference of the two gradient schemes, relative to the image mean, on ML.
SCHEMES_AGREE = 5e-3

LIGHT_TRAVEL = [0.3, -0.5, -1.0]  # the direction a directional emitter's light travels


def light(travel=LIGHT_TRAVEL, irradiance=1.0) -> dict:
    return {"type": "directional", "direction": list(travel),
            "irradiance": {"type": "rgb", "value": irradiance}}


def cell_centres(shape, to_world) -> np.ndarray:
    """World positions of the voxel centres of a [z, y, x] grid, as [z, y, x, 3]."""
    nz, ny, nx = shape
    z, y, x = np.meshgrid((np.arange(nz) + 0.5) / nz, (np.arange(ny) + 0.5) / ny,
                          (np.arange(nx) + 0.5) / nx, indexing="ij")
    local = np.stack([x, y, z, np.ones_like(x)], -1)
    return (local @ np.array(to_world.matrix, np.float64).T)[..., :3]


def integrator_for(write_grid, data, to_world=None, **kw):
    to_world = to_world or anisotropic()
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data), to_world), **kw))
    return scene.integrator()


def eval_gradient(integrator, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = mi.Point3f(*(mi.Float(points[:, i].astype(np.float32)) for i in range(3)))
    value, gradient = integrator.eval_gradient(p)
    return np.array(value, np.float64), np.array(gradient, np.float64).T.reshape(-1, 3)


def interior_points(rng, shape, to_world, margin: float, count: int = 400) -> np.ndarray:
    """Random world points at least ``margin`` voxels inside the outer voxel centres."""
    nz, ny, nx = shape
    res = np.array([nx, ny, nz], np.float64)
    g = rng.uniform(margin, res - 1 - margin, (count, 3))
    local = np.concatenate([(g + 0.5) / res, np.ones((count, 1))], -1)
    return (local @ np.array(to_world.matrix, np.float64).T)[:, :3]


# --------------------------------------------------------------------------- gradients

SHAPE = (7, 9, 8)  # z, y, x
SLOPE = np.array([3.0, -2.0, 5.0])


@pytest.mark.parametrize("scheme", ["grid", "sample"])
def test_linear_field_gradient_is_exact_everywhere(llvm, write_grid, rng, scheme):
    """D = c . x in world units: both schemes return c anywhere in the box, border included
    (one-sided differences are exact on linear data), on anisotropic voxels."""
    centres = cell_centres(SHAPE, anisotropic())
    data = 100.0 + centres @ SLOPE
    integrator = integrator_for(write_grid, data, gradient=scheme)
    points = interior_points(rng, SHAPE, anisotropic(), margin=0.0)
    value, gradient = eval_gradient(integrator, points)
    np.testing.assert_allclose(value, 100.0 + points @ SLOPE, rtol=GRADIENT_RTOL)
    atol = GRADIENT_RTOL * np.abs(SLOPE).max()
    if scheme == "sample":
        atol = max(atol, cancellation_atol(data, anisotropic()))
    np.testing.assert_allclose(gradient, np.broadcast_to(SLOPE, gradient.shape), atol=atol)


@pytest.mark.parametrize("scheme", ["grid", "sample"])
def test_quadratic_field_gradient_inside(llvm, write_grid, rng, scheme):
    """D = x^2 + x y + 3 z^2: central differences are exact on quadratics at the grid points and
    the exact gradient is linear, so scheme 1 is exact one voxel inside the border; scheme 2
    with a one-voxel step is the same function there (trilinear interpolation commutes with
    differencing)."""
    centres = cell_centres(SHAPE, anisotropic())
    x, y, z = centres[..., 0], centres[..., 1], centres[..., 2]
    integrator = integrator_for(write_grid, 10.0 + x**2 + x * y + 3.0 * z**2, gradient=scheme)
    points = interior_points(rng, SHAPE, anisotropic(), margin=1.0)
    px, py, pz = points.T
    # Trilinear interpolation of the linear exact gradient field: exact; of the data: not.
    want = np.stack([2 * px + py, px, 6 * pz], -1)
    _, gradient = eval_gradient(integrator, points)
    np.testing.assert_allclose(gradient, want, atol=GRADIENT_RTOL * np.abs(want).max())


def test_sample_scheme_with_half_step_differs_from_grid(llvm, write_grid, rng):
    """A half-voxel step is a different estimate (of the interpolant's own slope): both match
    the float64 twin, and they agree with each other only approximately on a quadratic."""
    centres = cell_centres(SHAPE, anisotropic())
    data = 10.0 + centres[..., 0] ** 2 + 3.0 * centres[..., 2] ** 2
    points = interior_points(rng, SHAPE, anisotropic(), margin=0.0)
    grid = R.Grid(data, np.linalg.inv(np.array(anisotropic().matrix, np.float64)))
    local = np.concatenate([points, np.ones((len(points), 1))], -1) @ grid.to_local.T
    results = {}
    for step in (1.0, 0.5):
        integrator = integrator_for(write_grid, data, gradient="sample", gradient_step=step)
        _, got = eval_gradient(integrator, points)
        want = R.world_gradient(grid, R.index_gradient_sample(grid, local[:, :3], step))
        np.testing.assert_allclose(got, want, atol=GRADIENT_RTOL * np.abs(want).max())
        results[step] = got
    _, grid_scheme = eval_gradient(integrator_for(write_grid, data, gradient="grid"), points)
    twin = R.world_gradient(grid, R.index_gradient_grid(grid, local[:, :3]))
    np.testing.assert_allclose(grid_scheme, twin, atol=GRADIENT_RTOL * np.abs(twin).max())
    scale = np.abs(grid_scheme).max()
    assert np.abs(results[0.5] - grid_scheme).max() > 1e-3 * scale
    assert np.abs(results[0.5] - grid_scheme).mean() < 0.2 * scale


def test_central_differences_match_numpy_gradient(rng):
    data = rng.random((5, 1, 6))
    got = grid.central_differences(data)
    np.testing.assert_allclose(got[..., 0], np.gradient(data, axis=2))
    np.testing.assert_allclose(got[..., 2], np.gradient(data, axis=0))
    assert np.all(got[..., 1] == 0.0)  # an axis of one voxel has no slope


# --------------------------------------------------------------------------- numerics


def test_blinn_phong_matches_twin(llvm, rng):
    count = 257
    normals = rng.normal(size=(count, 3))
    normals[:20] = 0.0  # flat regions
    view = rng.normal(size=(count, 3))
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    travel = np.array([[0.2, -0.4, -1.0], [-1.0, 0.3, 0.1]])
    irradiance = np.array([[1.0, 0.8, 0.6], [0.3, 0.3, 0.5]])
    for two_sided in (True, False):
        params = R.Shading(lights=list(zip(travel, irradiance, strict=True)),
                           base_color=(0.9, 0.7, 0.5), two_sided=two_sided)
        normal = R.outward_normal(normals, params.zero_gradient)
        want = R.blinn_phong(normal, view, R.lights_at(np.zeros((count, 3)), params), params)

        def vec(a):
            return mi.Vector3f(*(mi.Float(a[:, i].astype(np.float32)) for i in range(3)))

        n = shading.outward_normal(vec(normals), params.zero_gradient**2)
        lights = [(mi.Vector3f(*(-w / np.linalg.norm(w)).tolist()), mi.Color3f(*E.tolist()))
                  for w, E in zip(travel, irradiance, strict=True)]
        got = shading.blinn_phong(n, vec(view), lights, mi.Color3f(*params.base_color),
                                  params.ambient, params.diffuse, params.specular,
                                  params.shininess, two_sided)
        got = np.array(got, np.float64).T
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, want, atol=1e-5)
        # zero gradient: ambient only
        np.testing.assert_allclose(got[:20], np.broadcast_to(
            params.ambient * np.array(params.base_color), (20, 3)), atol=1e-7)


# --------------------------------------------------------------------------- renders


def shaded_scene(write_grid, rng, *, emitters=None, sensor="perspective", **kw):
    data = rng.random((7, 6, 5)).astype(np.float32) * 200.0
    data[2:4, 2:4, :] = 0.0
    kw.setdefault("termination_threshold", 1.0)
    kw.setdefault("transfer", "shaded")
    d = scene_dict(volume_dict(write_grid(data), anisotropic()), sensor=sensor, width=12,
                   height=10, origin=(0.4, 0.3, 3.0), **kw)
    for i, emitter in enumerate(emitters if emitters is not None else [light()]):
        d[f"light{i}"] = emitter
    return mi.load_dict(d), data


def reference_shaded(scene, data, params: R.Shading, **kw):
    integrator = scene.integrator()
    origins, directions, shape = camera_rays(scene)
    grid = R.Grid(data, volume_to_local(integrator.volume))
    intensity, opacity = R.render_rays(grid, origins, directions, shading=params,
                                       unit_step=integrator.unit_step,
                                       max_value=integrator.max_value, **kw)
    return intensity.reshape(shape + (3,)), opacity.reshape(shape)


@pytest.mark.parametrize("scheme", ["grid", "sample"])
@pytest.mark.parametrize(("mode", "n"), [("none", 1), ("lacroute", 3), ("newman", 5),
                                         ("exact", 2), ("geometric", 3)])
def test_shaded_render_matches_reference(jit_variant, write_grid, rng, scheme, mode, n):
    scene, data = shaded_scene(write_grid, rng, gradient=scheme, correction=mode,
                               oversampling=n, base_color=[0.9, 0.8, 0.6],
                               emitters=[light(irradiance=[1.0, 0.9, 0.8]),
                                         light([-1.0, 0.2, -0.3], [0.3, 0.3, 0.4])])
    img = render(scene)
    params = R.Shading(lights=[(LIGHT_TRAVEL, [1.0, 0.9, 0.8]), ([-1.0, 0.2, -0.3],
                                                                 [0.3, 0.3, 0.4])],
                       gradient=scheme, base_color=(0.9, 0.8, 0.6))
    want, opacity = reference_shaded(scene, data, params, correction=mode, oversampling=n)
    assert np.abs(want[..., 0] - want[..., 2]).max() > 0.01  # colour matters
    np.testing.assert_allclose(img[..., :3], want, atol=SHADED_ATOL)
    np.testing.assert_allclose(img[..., 3], opacity, atol=SHADED_ATOL)


def test_point_light_and_one_sided(llvm, write_grid, rng):
    position, intensity = [0.5, 1.5, 2.0], [4.0, 3.0, 2.0]
    scene, data = shaded_scene(write_grid, rng, correction="lacroute", oversampling=2,
                               two_sided=False, shininess=7.5,
                               emitters=[{"type": "point", "position": position,
                                          "intensity": {"type": "rgb", "value": intensity}}])
    params = R.Shading(lights=[], point_lights=[(position, intensity)], two_sided=False,
                       shininess=7.5)
    want, _ = reference_shaded(scene, data, params, correction="lacroute", oversampling=2)
    np.testing.assert_allclose(render(scene)[..., :3], want, atol=SHADED_ATOL)


def test_schemes_agree_on_smooth_data(llvm):
    """The paper finds the two schemes look alike; on the Marschner–Lobb volume (smooth,
    sampled near Nyquist) with a one-voxel step they are the same function inside the volume,
    so images differ only through the outer voxel layer every ray crosses twice (measured by
    scripts/method_numbers.py: figures/method_numbers.csv)."""
    from mi_opacorr.scenes import default_scene

    images = {}
    for scheme in ("grid", "sample"):
        d = default_scene(resolution=48, correction="lacroute", oversampling=2,
                          transfer="shaded", gradient=scheme)
        d["light"] = light()
        images[scheme] = render(mi.load_dict(d))[..., :3]
    diff = np.abs(images["grid"] - images["sample"])
    assert images["grid"].mean() > 0.05
    assert diff.mean() < SCHEMES_AGREE * images["grid"].mean()


def test_constant_volume_is_ambient_closed_form(llvm, write_grid):
    """No gradient anywhere: every sample gets the ambient colour, so the render is
    k_a base (1 - (1 - a)^L) through L voxels (no NaN from normalizing a zero vector)."""
    a, depth = 0.3, 6
    data = np.full((depth, 4, 4), a * 255.0, np.float32)
    to_world = mi.ScalarTransform4f().translate([-1.0, -1.0, -1.5]).scale([2.0, 2.0, 3.0])
    base = np.array([0.5, 1.0, 0.25])
    d = scene_dict(volume_dict(write_grid(data), to_world), width=8, height=8,
                   max_value=255.0, transfer="shaded", base_color=base.tolist(),
                   ambient=0.4, termination_threshold=1.0)
    d["light"] = light()
    img = render(mi.load_dict(d))
    assert np.all(np.isfinite(img))
    want = 0.4 * base * (1.0 - (1.0 - a) ** depth)
    np.testing.assert_allclose(img[..., :3], np.broadcast_to(want, img[..., :3].shape),
                               atol=2e-6)


def test_no_emitters_renders_ambient_only(llvm, write_grid, rng):
    scene, data = shaded_scene(write_grid, rng, emitters=[], correction="lacroute",
                               oversampling=2, ambient=0.5, base_color=[1.0, 0.5, 0.2])
    img = render(scene)
    gray_opacity = reference_shaded(scene, data, R.Shading(lights=[]), correction="lacroute",
                                    oversampling=2)[1]
    want = 0.5 * np.array([1.0, 0.5, 0.2]) * gray_opacity[..., None]
    np.testing.assert_allclose(img[..., :3], want, atol=SHADED_ATOL)


# --------------------------------------------------------------------------- specialization


def kernel(scene) -> dict:
    k = march_kernel(scene)
    ir = kernel_ir(k)
    return {"hash": k["hash"], "ops": k["operation_count"],
            "gathers": ir.count("call <16 x float> @llvm.masked.gather")
            + ir.count("call <8 x float> @llvm.masked.gather"),
            "packets": ir.count("call fastcc [4 x")}


def test_each_transfer_traces_only_its_own_lookups(llvm, write_grid, rng):
    """Gray traces no gradient code whatever the shading parameters say; ``grid`` gathers the
    4 floats (value + gradient) of each corner as one packet, ``sample`` makes 7 trilinear
    lookups."""
    gray, _ = shaded_scene(write_grid, rng, transfer="gray", gradient="sample", ambient=0.3,
                           max_value=200.0)
    gray_plain = mi.load_dict(scene_dict(volume_dict(write_grid(np.ones((7, 6, 5))),
                                                     anisotropic()), sensor="perspective",
                                         width=12, height=10, origin=(0.4, 0.3, 3.0),
                                         termination_threshold=1.0, max_value=200.0))
    k_gray, k_plain = kernel(gray), kernel(gray_plain)
    assert k_gray["hash"] == k_plain["hash"]  # shading parameters and lights: no code
    k_grid = kernel(shaded_scene(write_grid, rng, gradient="grid")[0])
    k_sample = kernel(shaded_scene(write_grid, rng, gradient="sample")[0])
    k_ambient = kernel(shaded_scene(write_grid, rng, emitters=[])[0])
    # one 4-float packet (value + gradient) per corner replaces the gray corner gathers
    assert k_grid["packets"] == 8 and k_grid["gathers"] == k_gray["gathers"] - 8
    assert k_gray["packets"] == k_sample["packets"] == k_ambient["packets"] == 0
    assert k_sample["gathers"] == k_gray["gathers"] + 6 * 8  # + 6 trilinear lookups
    assert k_ambient["ops"] < k_grid["ops"]
    assert k_ambient["gathers"] == k_gray["gathers"]  # no gradient without lights


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(("key", "value", "message"), [
    ("gradient", "sobel", "unknown gradient 'sobel'; allowed values: grid, sample"),
    ("gradient_step", 0.0, "'gradient_step' (a step in voxels) must be a finite number > 0"),
    ("shininess", -1.0, "'shininess' (the specular exponent) must be a finite number > 0"),
    ("ambient", -0.1, "'ambient' must be a finite number >= 0"),
    ("specular", float("nan"), "'specular' must be a finite number >= 0"),
    ("base_color", [1.0, -2.0, 0.5], "'base_color' must be an RGB colour"),
    ("base_color", "red", "'base_color' must be an RGB colour"),
    ("base_color", "1, 2", "'base_color' must be an RGB colour"),
    ("two_sided", "yes", "'two_sided' must be a boolean"),
])
def test_bad_shading_parameters(llvm, write_grid, key, value, message):
    d = scene_dict(volume_dict(write_grid(np.ones((3, 3, 3)))), transfer="shaded",
                   **{key: value})
    with pytest.raises(Exception, match=message.replace("(", r"\(").replace(")", r"\)")):
        mi.load_dict(d)


def test_environment_lights_the_background_not_the_volume(llvm, write_grid, rng):
    """A constant environment is seen through the shaded volume (behind its transmittance)
    and does not light it: the volume is lit by the delta emitters alone."""
    env = {"type": "constant", "radiance": {"type": "rgb", "value": [0.5, 0.25, 1.0]}}
    alone, _ = shaded_scene(write_grid, rng, correction="lacroute", oversampling=2)
    seen, _ = shaded_scene(write_grid, np.random.default_rng(20261213), correction="lacroute",
                           oversampling=2, emitters=[light(), env])
    volume, full = render(alone), render(seen)
    want = volume[..., :3] + (1.0 - volume[..., 3:4]) * np.array([0.5, 0.25, 1.0])
    np.testing.assert_allclose(full[..., :3], want, atol=1e-6)
    assert (volume[..., 3] < 0.5).any()  # the environment shows somewhere


def test_gradient_table_built_by_drjit_matches_numpy(llvm, write_grid, rng):
    """The grid scheme's [D, gradient] table is built by Dr.Jit at load: equal to the float64
    numpy build for integer data, within float32 rounding for float data."""
    for data in ((rng.random((5, 6, 7)) * 255.0).round(), rng.random((5, 6, 7)) * 3.0):
        integrator = mi.load_dict(scene_dict(volume_dict(write_grid(data)),
                                             transfer="shaded")).integrator()
        want = np.array(integrator.grid.pack_value_gradient(integrator.grid.values()))
        got = np.array(integrator._packed)
        if np.all(data == data.round()):
            np.testing.assert_array_equal(got, want)
        else:
            np.testing.assert_allclose(got, want, rtol=2e-7, atol=1e-6)
