"""The volume inside a Mitsuba scene: surfaces and environments behind and through it, the
nested integrator, its AOVs and the derivatives, against the float64 twin."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import camera_rays, march_kernels, render, scene_dict, volume_dict
from test_differentiable import DATA_STEP, GRADIENT_RTOL, check_derivatives
from test_render import RENDER_ATOL
from test_trace import render_kernels

from mi_opacorr import datasets
from mi_opacorr import twin as R
from mi_opacorr.grid import volume_to_local
from mi_opacorr.scenes import default_scene, scene_path

#: The radiance of the emissive rectangles and of the constant environment (RGB).
RECTANGLE_RADIANCE = (0.2, 0.5, 1.0)
ENVIRONMENT_RADIANCE = (1.0, 0.5, 0.25)

#: A plane through the volume at a depth that is not voxel aligned (world z; the volume
#: spans z in [-0.7, 0.6] with 7 voxels of 0.186).
CUT_Z = 0.137

CUT_MODES = ("none", "lacroute", "newman", "exact", "geometric", "preintegrated")


def rectangle(z: float, radiance=None, half_size: float = 3.0) -> dict:
    """A rectangle facing +z at depth ``z``, larger than every camera's view of the volume;
    emissive where ``radiance`` is given (its radiance is then exact whatever the sampler:
    no other emitter lights it)."""
    shape = {"type": "rectangle",
             "to_world": mi.ScalarTransform4f().translate([0.0, 0.0, z]).scale(half_size)}
    if radiance is not None:
        shape["emitter"] = {"type": "area", "radiance": {"type": "rgb", "value": radiance}}
    return shape


def volume_scene(write_grid, rng, sensor="orthographic", extra=None, **kw):
    data = rng.random((7, 6, 5)).astype(np.float32) * 200.0
    to_world = mi.ScalarTransform4f().translate([-0.9, -0.8, -0.7]).scale([1.7, 1.5, 1.3])
    kw.setdefault("termination_threshold", 1.0)
    d = scene_dict(volume_dict(write_grid(data), to_world), sensor=sensor, width=12,
                   height=10, origin=(0.4, 0.3, 3.0), **kw)
    d.update(extra or {})
    return mi.load_dict(d), data


def twin_render(scene, data, t_cut=None, **kw):
    """The float64 twin's ``(I[H, W], opacity[H, W])``, marched in front of ``t_cut``."""
    integrator = scene.integrator()
    origins, directions, shape = camera_rays(scene)
    grid = R.Grid(data, volume_to_local(integrator.volume))
    intensity, opacity = R.render_rays(
        grid, origins, directions, unit_step=integrator.unit_step,
        max_value=integrator.max_value, t_cut=None if t_cut is None else t_cut(origins,
                                                                                directions),
        **kw)
    return intensity.reshape(shape), opacity.reshape(shape)


def plane_distance(z: float):
    def t_cut(origins, directions):
        d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
        return (z - origins[:, 2]) / d[:, 2]
    return t_cut


@pytest.mark.parametrize("sensor", ["orthographic", "perspective"])
@pytest.mark.parametrize("mode", ["lacroute", "newman"])
def test_emissive_rectangle_behind(llvm, write_grid, rng, sensor, mode):
    """L = L_volume + T L_rectangle per pixel, the rectangle exact (it is only emissive)."""
    back = {"back": rectangle(-1.5, RECTANGLE_RADIANCE)}
    scene, data = volume_scene(write_grid, rng, sensor, back, correction=mode, oversampling=3)
    img = render(scene)
    I, A = twin_render(scene, data, correction=mode, oversampling=3)
    want = I[..., None] + (1.0 - A)[..., None] * np.array(RECTANGLE_RADIANCE)
    np.testing.assert_allclose(img[..., :3], want, atol=RENDER_ATOL)
    np.testing.assert_allclose(img[..., 3], 1.0, atol=RENDER_ATOL)  # the rectangle covers all
    assert (A > 0.3).mean() > 0.3 and (A < 0.9).mean() > 0.2  # both terms matter


def test_constant_environment_through_the_volume(llvm, write_grid, rng):
    """Rays that miss everything see the environment through the volume."""
    env = {"env": {"type": "constant", "radiance": {"type": "rgb",
                                                     "value": ENVIRONMENT_RADIANCE}}}
    scene, data = volume_scene(write_grid, rng, extra=env, correction="newman",
                               oversampling=2)
    img = render(scene)
    I, A = twin_render(scene, data, correction="newman", oversampling=2)
    want = I[..., None] + (1.0 - A)[..., None] * np.array(ENVIRONMENT_RADIANCE)
    np.testing.assert_allclose(img[..., :3], want, atol=RENDER_ATOL)
    np.testing.assert_allclose(img[..., 3], 1.0, atol=RENDER_ATOL)
    assert (A == 0).any()  # some pixels miss the volume and see the environment alone


@pytest.mark.parametrize("mode", CUT_MODES)
def test_plane_through_the_volume(llvm, write_grid, rng, mode):
    """A plane at a depth that is not voxel aligned ends every ray's march there: the twin's
    march truncated at the plane (samples behind it dropped, the per-voxel corrections of
    the cut voxel kept), plus the plane's radiance behind the transmittance."""
    plane = {"cut": rectangle(CUT_Z, RECTANGLE_RADIANCE)}
    scene, data = volume_scene(write_grid, rng, "perspective", plane, correction=mode,
                               oversampling=3)
    img = render(scene)
    I, A = twin_render(scene, data, plane_distance(CUT_Z), correction=mode, oversampling=3)
    want = I[..., None] + (1.0 - A)[..., None] * np.array(RECTANGLE_RADIANCE)
    np.testing.assert_allclose(img[..., :3], want, atol=RENDER_ATOL)
    uncut, _ = twin_render(scene, data, correction=mode, oversampling=3)
    assert np.abs(uncut - I).max() > 0.05  # the cut removes a visible part of the volume


def test_shapes_without_nested_integrator_render_with_path(llvm, write_grid, rng):
    """No nested integrator: Mitsuba's default 'path' renders the shapes (never ignored)."""
    back = {"back": rectangle(-1.5, RECTANGLE_RADIANCE)}
    default, _ = volume_scene(write_grid, rng, extra=back, correction="lacroute",
                              oversampling=2)
    explicit, _ = volume_scene(write_grid, np.random.default_rng(20261213), extra=back,
                               correction="lacroute", oversampling=2,
                               nested={"type": "path"})
    img = render(default)
    assert img[..., 2].min() > 0.1  # the blue rectangle shows everywhere
    np.testing.assert_array_equal(img, render(explicit))


def test_no_shapes_traces_no_intersection(llvm):
    """A scene without shapes or environment pays nothing: a rectangle behind the volume
    adds the intersection and the nested integrator to the one kernel."""
    plain = render_kernels(correction="newman", oversampling=3)
    scene = default_scene(resolution=16, correction="newman", oversampling=3)
    scene["back"] = rectangle(-1.5, RECTANGLE_RADIANCE)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        dr.eval(mi.render(mi.load_dict(scene)))
        with_shape = march_kernels(dr.kernel_history(), 16 * 16)
    assert len(plain) == 1
    assert with_shape[0]["operation_count"] > plain[0]["operation_count"]


def test_nested_aovs_pass_through(llvm, write_grid, rng):
    """An 'aov' nested integrator's channels follow opacorr's opacity; its depth is the
    rectangle's distance."""
    nested = {"type": "aov", "aovs": "dd.y:depth"}
    scene, _ = volume_scene(write_grid, rng, extra={"back": rectangle(-1.5)},
                            correction="lacroute", oversampling=2, nested=nested)
    integrator = scene.integrator()
    assert integrator.aov_names()[0] == "opacity" and len(integrator.aov_names()) == 2
    img = render(scene)
    assert img.shape[-1] == 5
    origins, directions, shape = camera_rays(scene)
    depth = plane_distance(-1.5)(origins, directions).reshape(shape)
    np.testing.assert_allclose(img[..., 4], depth, rtol=1e-5)


def test_volume_gradient_with_a_rectangle_behind(llvm, write_grid, rng):
    """The volume stays differentiable in front of a surface (its radiance is constant)."""
    data = (20.0 + 180.0 * rng.random((5, 6, 7))).astype(np.float32)
    d = scene_dict(volume_dict(write_grid(data), mi.ScalarTransform4f().translate([-0.5] * 3)),
                   sensor="perspective", width=8, height=7, origin=(0.3, 0.4, 3.0),
                   termination_threshold=1.0, correction="newman", oversampling=3,
                   max_value=255.0)
    d["back"] = rectangle(-1.0, RECTANGLE_RADIANCE)
    d["cut"] = rectangle(0.1, None, half_size=0.2)  # a small diffuse square in the volume
    check_derivatives(mi.load_dict(d), "volume.data", DATA_STEP, rng, GRADIENT_RTOL)


@pytest.mark.parametrize(("nested", "message"), [
    ({"type": "ptracer"}, "'nested' must be a sampling integrator"),
    ({"type": "diffuse"}, "'nested' must be a sampling integrator"),
])
def test_bad_nested_integrator_is_one_line(llvm, write_grid, nested, message):
    d = scene_dict(volume_dict(write_grid(np.ones((3, 3, 3)))), nested=nested)
    with pytest.raises(Exception, match=message):
        mi.load_dict(d)


def test_opacorr_in_opacorr_is_refused(llvm, write_grid):
    inner = scene_dict(volume_dict(write_grid(np.ones((3, 3, 3)))))["integrator"]
    d = scene_dict(volume_dict(write_grid(np.ones((3, 3, 3)))), nested=inner)
    with pytest.raises(Exception, match="an 'opacorr' is nested in 'opacorr'"):
        mi.load_dict(d)


def test_two_nested_integrators_are_refused(llvm, write_grid, tmp_path):
    path = write_grid(np.ones((3, 3, 3)))
    xml = tmp_path / "two.xml"
    xml.write_text(f"""<scene version="3.0.0">
  <integrator type="opacorr">
    <volume type="gridvolume" name="volume"><string name="filename" value="{path}"/></volume>
    <integrator type="path"/>
    <integrator type="direct"/>
  </integrator>
</scene>""")
    with pytest.raises(Exception, match="2 objects are nested"):
        mi.load_file(str(xml))


def test_example_scene_renders_the_ct_on_its_table(llvm):
    """scenes/ct_on_table.xml: the engine in front of the table, the table and sky around."""
    try:
        folder = datasets.data_dir()
    except datasets.DataError as e:
        pytest.skip(str(e))
    volume = folder / datasets.DATASETS["engine"].path
    scene = mi.load_file(str(scene_path("ct_on_table")), volume=str(volume), resolution=32,
                         height=24, spp=2)
    assert isinstance(scene.integrator().nested, mi.MonteCarloIntegrator)  # the child 'path'
    img = render(scene)
    assert np.isfinite(img).all()
    np.testing.assert_allclose(img[..., 3], 1.0, atol=1e-6)  # table or sky everywhere
    assert img[0, :, 2].mean() > img[0, :, 0].mean()  # the sky at the top is blue
    assert img[12, 16, :3].mean() > 0.2  # the engine at the centre is lit


@pytest.mark.parametrize("scene_light", ["paths", "composite"])
def test_opacity_under_partial_coverage(llvm, write_grid, rng, scene_light):
    """A small emissive square behind part of the volume: the opacity AOV is
    ``(1 - T) + T coverage`` with coverage 1 where the camera ray meets the square and 0
    elsewhere (no environment), against the twin's T and the square's own outline."""
    half = 0.45
    back = {"back": rectangle(-1.5, RECTANGLE_RADIANCE, half_size=half)}
    scene, data = volume_scene(write_grid, rng, extra=back, correction="lacroute",
                               oversampling=2, scene_light=scene_light)
    img = render(scene)
    _, A = twin_render(scene, data, correction="lacroute", oversampling=2)
    origins, directions, shape = camera_rays(scene)
    hit = origins + plane_distance(-1.5)(origins, directions)[:, None] * (
        directions / np.linalg.norm(directions, axis=-1, keepdims=True))
    coverage = ((np.abs(hit[:, 0]) < half) & (np.abs(hit[:, 1]) < half)).reshape(shape)
    assert 0 < coverage.sum() < coverage.size  # part of the image only
    want = A + (1.0 - A) * coverage
    np.testing.assert_allclose(img[..., 3], want, atol=RENDER_ATOL)
    assert (A[~coverage] < 0.999).any()  # T > 0 where the square is missing: it shows
