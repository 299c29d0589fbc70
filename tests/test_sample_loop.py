"""The shaded march's sample loop (:func:`mi_opacorr.march.sample_step`): a unit step's
N samples one at a time instead of unrolled in the voxel loop's body, where the correction
is per sample. The same sample positions, corrections, cut and compositing order, so the
same image bit for bit; taken where it was measured to pay (shaded renders at N >= 3 that
reuse nothing from the last cell: bench_sample_loop)."""

from __future__ import annotations

import copy

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import empty_cornered_raw

from mi_opacorr import grid as grid_module
from mi_opacorr import load_volume, plans, wavefront
from mi_opacorr.corrections import correction_for, sample_correction_for
from mi_opacorr.volume_scenes import volume_scene

pytestmark = pytest.mark.usefixtures("llvm")  # the tiled render is the LLVM variants'

DIMS = (20, 18, 22)
RESOLUTION = (24, 20)
OBLIQUE = "30,20"


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    path = empty_cornered_raw(tmp_path_factory.mktemp("samples"), DIMS, 29, (12, 10))
    return load_volume(path, dims=DIMS, dtype="uint8")


@pytest.fixture
def out_of_cache(monkeypatch):
    """Shaded packed grids read their lookup tables, not the in-cache float table."""
    monkeypatch.setattr(grid_module, "IN_CACHE_TABLE_BYTES", 0)


def scene_of(volume, view: str = OBLIQUE, **parameters):
    return mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer="shaded",
                                     **parameters))


def render_plan(scene):
    _, _, ray, _, _ = wavefront.camera_rays(scene, scene.sensors()[0], 0, 1, [])
    return plans.render_plan(scene.integrator(), mi.Ray3f(ray))


def images(scene) -> tuple:
    """The image with the sample loop where the render takes it, and with it switched off."""
    out = []
    for loop in (True, False):
        scene.integrator()._sample_loop = loop
        out.append(np.asarray(mi.render(scene)))
    return tuple(out)


@pytest.mark.parametrize("view, parameters, loop", [
    (OBLIQUE, {"oversampling": 3}, True),
    (OBLIQUE, {"oversampling": 5, "correction": "none"}, True),
    (OBLIQUE, {"oversampling": 2}, False),  # even: the unrolled body
    (OBLIQUE, {"oversampling": 3, "correction": "newman"}, False),  # per voxel
    (OBLIQUE, {"oversampling": 3, "correction": "preintegrated"}, False),
    ("-z", {"oversampling": 5}, False),  # the grid as stored: the last cell's reads
    ("+x", {"oversampling": 5}, False),  # the face shift
    ("-z", {"oversampling": 5, "corner_reuse": False}, True),  # nothing reused
    (OBLIQUE, {"oversampling": 5, "lookup_memory": 0.0}, False),  # the cell cache
])
def test_the_sample_loop_is_taken_where_it_pays(volume, out_of_cache, view, parameters, loop):
    parameters.setdefault("correction", "lacroute")
    reuse = parameters.pop("corner_reuse", True)
    scene = scene_of(volume, view, **parameters)
    scene.integrator()._corner_reuse = reuse
    assert render_plan(scene).sample_loop == loop


def test_gray_renders_keep_the_unrolled_body(volume):
    scene = mi.load_dict(volume_scene(volume, OBLIQUE, RESOLUTION, correction="lacroute",
                                      oversampling=5))
    assert not render_plan(scene).sample_loop


@pytest.mark.parametrize("parameters", [
    {"correction": "lacroute", "oversampling": 3},
    {"correction": "lacroute", "oversampling": 4, "termination_threshold": 0.5,
     "max_value": 60.0},  # rays end inside a unit step: its samples still all count
    {"correction": "none", "oversampling": 5, "transfer_function": "window"},
    {"correction": "lacroute", "oversampling": 3, "jitter": True},
    {"correction": "lacroute", "oversampling": 3, "empty_space_skipping": False},
])
def test_the_sample_loop_keeps_the_image(volume, out_of_cache, parameters):
    scene = scene_of(volume, **parameters)
    assert render_plan(scene).sample_loop
    looped, unrolled = images(scene)
    assert np.any(unrolled[..., 3] > 0.1)  # the volume is in the picture
    np.testing.assert_array_equal(looped, unrolled)


def test_the_in_cache_table_keeps_the_image(volume):
    """The float table's lookups (small grids) in the loop: the same image."""
    scene = scene_of(volume, oversampling=3, correction="lacroute")
    assert scene.integrator().grid.float_table and render_plan(scene).sample_loop
    looped, unrolled = images(scene)
    np.testing.assert_array_equal(looped, unrolled)


def test_a_cut_drops_the_same_samples(volume, out_of_cache):
    """A surface's distance ends each ray's samples where the unrolled body's cut does."""
    scene = scene_of(volume, oversampling=3, correction="lacroute")
    integrator = scene.integrator()
    _, _, ray, _, _ = wavefront.camera_rays(scene, scene.sensors()[0], 0, 1, [])
    ray = mi.Ray3f(ray)
    box_t, _ = integrator.grid.box_interval(*integrator.grid.ray_to_grid(ray))
    depth = 0.37 * (1.0 + mi.Float(dr.arange(mi.UInt32, dr.width(box_t)) % 7))
    t_cut = dr.select(dr.isfinite(box_t), box_t + depth, dr.inf)
    out = []
    for loop in (True, False):
        plan = copy.copy(plans.render_plan(integrator, ray))
        plan.sample_loop = loop
        L, T = integrator._march(plan, scene, None, ray, mi.Bool(True), mi.Float(t_cut))
        out.append((np.asarray(L), np.asarray(T)))
    (L_loop, T_loop), (L_unrolled, T_unrolled) = out
    assert np.ptp(T_unrolled) > 0.1  # the cut leaves rays of different transmittance
    np.testing.assert_array_equal(L_loop, L_unrolled)
    np.testing.assert_array_equal(T_loop, T_unrolled)


@pytest.mark.parametrize("name, oversampling", [("none", 3), ("lacroute", 3),
                                                ("lacroute", 4), ("lacroute", 1)])
def test_a_sample_alone_is_corrected_as_in_its_voxel(name, oversampling):
    """The per-sample correction gives each sample what the voxel's correction gives it."""
    rng = np.random.default_rng(7)
    alphas = [mi.Float(rng.random(64).astype(np.float32)) for _ in range(oversampling)]
    alphas[0][3] = 0.0
    alphas[-1][5] = 1.0
    one = sample_correction_for(name, oversampling)
    for a, voxel in zip(alphas, correction_for(name, oversampling)(alphas), strict=True):
        np.testing.assert_array_equal(np.asarray(one(a)), np.asarray(voxel))


@pytest.mark.parametrize("name", ["newman", "exact", "geometric"])
def test_per_voxel_corrections_have_no_sample_form(name):
    assert sample_correction_for(name, 3) is None
    assert sample_correction_for(name, 1) is not None  # N = 1: nothing to correct
