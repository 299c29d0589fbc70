"""The volume as a Mitsuba medium (mi_opacorr.medium) under ``volpath``: an absorbing slab's
shadow agrees with opacorr's traced shadow (and the closed form) within 3 standard errors;
its extinction is Lacroute's continuous limit; a medium without a volume is one line."""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import pytest
from helpers import volume_dict
from test_light_paths import (
    ALBEDO,
    BLACK,
    DELTA,
    SLAB_OPACITY,
    SLAB_ORIGIN,
    SLAB_VOXELS,
    floor,
    floor_rays,
    sample,
    slab_scene,
    slab_to_world,
    unshadowed,
)

SPP = 64
WIDTH = 16


def medium_slab_scene(path) -> mi.Scene:
    """The slab of test_light_paths as a medium in a null-BSDF cube, under ``volpath``."""
    size = [n * DELTA for n in SLAB_VOXELS]
    cube = mi.ScalarTransform4f().translate(
        [o + s / 2 for o, s in zip(SLAB_ORIGIN, size, strict=True)]).scale(
        [s / 2 for s in size])  # a cube spans [-1, 1]^3, the grid [0, 1]^3
    toward_light = [math.sin(math.radians(60.0)), 0.0, math.cos(math.radians(60.0))]
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "volpath", "max_depth": 3},
        "sensor": {"type": "orthographic",
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0],
                                                              up=[0, 1, 0]) @
                   mi.ScalarTransform4f().scale([0.3, 0.3, 1.0]),
                   "sampler": {"type": "independent", "sample_count": SPP},
                   "film": {"type": "hdrfilm", "width": WIDTH, "height": WIDTH,
                            "rfilter": {"type": "box"}, "pixel_format": "rgb"}},
        "sun": {"type": "directional", "direction": [-c for c in toward_light],
                "irradiance": {"type": "rgb", "value": 2.0}},
        "floor": floor({"type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}}),
        "slab": {"type": "cube", "to_world": cube, "bsdf": {"type": "null"},
                 "interior": {"type": "opacorr_medium", "max_value": 1.0,
                              "volume": volume_dict(path, slab_to_world())}},
    })


def test_absorbing_slab_shadow_agrees_with_opacorr(llvm, write_grid):
    data = np.full(SLAB_VOXELS[::-1], SLAB_OPACITY, np.float32)
    path = write_grid(data)
    pixels = np.array(mi.render(medium_slab_scene(path)), np.float64)[..., 0].ravel()
    mean, standard_error = pixels.mean(), pixels.std(ddof=1) / math.sqrt(pixels.size)
    traced, _ = sample(slab_scene(write_grid, data, {"floor": floor({
        "type": "diffuse", "reflectance": {"type": "rgb", "value": ALBEDO}})},
        correction="lacroute", oversampling=2, color_points=BLACK,
        nested={"type": "path", "max_depth": 2}), *floor_rays())
    assert standard_error > 0.0
    assert abs(mean - traced.mean()) < 3.0 * standard_error + 1e-6
    # both against the closed form: 8 unit steps of (1 - a)
    np.testing.assert_allclose(traced, unshadowed() * (1 - SLAB_OPACITY) ** 8, rtol=2e-5)
    assert abs(mean - unshadowed() * (1 - SLAB_OPACITY) ** 8) < 3.0 * standard_error + 1e-6


def test_extinction_is_lacroutes_continuous_limit(llvm):
    from mi_opacorr.medium import extinction  # defined for the active variant
    a, step = np.array([0.0, 0.3, 0.9]), 0.25
    # (1 - a)^(L / step) = exp(-sigma_t L) for every length L
    for length in (0.1, 0.25, 1.7):
        np.testing.assert_allclose(np.exp(-extinction(a, step) * length),
                                   (1.0 - a) ** (length / step), rtol=1e-12)
    assert np.isfinite(extinction(np.array([1.0]), step)).all()


def test_medium_without_a_volume_is_one_line(llvm):
    with pytest.raises(Exception, match=r"opacorr_medium: no volume; nest the grid"):
        mi.load_dict({"type": "opacorr_medium"})


def test_example_scene_renders_the_engine_as_a_medium(llvm):
    """scenes/ct_medium.xml: volpath through the engine's medium, the table and sky around."""
    from mi_opacorr import datasets
    from mi_opacorr.scenes import scene_path
    try:
        folder = datasets.data_dir()
    except datasets.DataError as e:
        pytest.skip(str(e))
    scene = mi.load_file(str(scene_path("ct_medium")),
                         volume=str(folder / datasets.DATASETS["engine"].path),
                         resolution=16, height=12, spp=2)
    img = np.array(mi.render(scene), np.float64)
    assert np.isfinite(img).all() and img[0, :, 2].mean() > img[0, :, 0].mean()  # the sky
