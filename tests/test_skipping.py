"""Lossless empty-space skipping: the image is bit for bit the plain march's, for every
correction, N, lighting model, jitter and transfer function; the macro cells' value ranges
cover every sample; skipping turns itself off where it cannot pay or is not lossless."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import render, scene_dict, volume_dict

from mi_opacorr.grid import MACRO_APRON, MACRO_CELL, macro_ranges
from mi_opacorr.transfer import TransferFunction, zero_opacity

LIGHT = [0.3, -0.5, -1.0]
WINDOW = "60 0 200 0.9"


@pytest.fixture
def sparse(write_grid, rng):
    """Mostly air: random values in two blobs, zero elsewhere (many empty macro cells)."""
    data = np.zeros((24, 20, 28), np.float32)
    data[3:9, 4:12, 5:15] = rng.random((6, 8, 10)) * 255.0
    data[14:22, 10:18, 16:26] = rng.random((8, 8, 10)) * 120.0  # below the window's start
    return write_grid(data)


def both(path, **kw) -> tuple[np.ndarray, np.ndarray, object]:
    images, scenes = [], []
    for skipping in (False, True):
        spec = scene_dict(volume_dict(path), width=24, height=20, empty_space_skipping=skipping,
                          **kw)
        spec["light"] = {"type": "directional", "direction": LIGHT}
        scene = mi.load_dict(spec)
        scenes.append(scene)
        images.append(render(scene))
    return images[0], images[1], scenes[1].integrator()


@pytest.mark.parametrize("mode", ["none", "lacroute", "newman", "exact", "geometric"])
@pytest.mark.parametrize("n", [1, 3])
@pytest.mark.parametrize("tf", [{}, {"opacity_points": WINDOW}])
def test_skipping_is_bit_for_bit(llvm, sparse, mode, n, tf):
    plain, skipped, integrator = both(sparse, correction=mode, oversampling=n, **tf)
    assert integrator._plan.skip is not None and integrator._plan.skip.fraction > 0.3
    assert plain[..., 3].max() > 0.1
    np.testing.assert_array_equal(skipped, plain)


@pytest.mark.parametrize("extra", [{"transfer": "shaded"}, {"jitter": True},
                                   {"termination_threshold": 1.0},
                                   {"transfer": "shaded", "color_points": "0 1 0 0 255 0 0 1"}])
def test_skipping_is_bit_for_bit_shaded_jittered(llvm, sparse, extra):
    plain, skipped, _ = both(sparse, correction="lacroute", oversampling=2,
                             opacity_points=WINDOW, **extra)
    np.testing.assert_array_equal(skipped, plain)


def test_macro_ranges_cover_every_sample(rng):
    values = rng.random((13, 17, 21))
    lo, hi = macro_ranges(values)
    for cell in np.ndindex(lo.shape):
        window = tuple(slice(max(c * MACRO_CELL - MACRO_APRON, 0),
                             min((c + 1) * MACRO_CELL + MACRO_APRON, n))
                       for c, n in zip(cell, values.shape, strict=True))
        assert lo[cell] == values[window].min() and hi[cell] == values[window].max()


def test_zero_opacity_ranges():
    tf = TransferFunction(((0.0, 0.0), (50.0, 0.0), (60.0, 0.5), (70.0, 0.0), (255.0, 0.0)))
    lo = np.array([0.0, 0.0, 55.0, 71.0, 0.0])
    hi = np.array([49.0, 50.0, 56.0, 255.0, 255.0])
    np.testing.assert_array_equal(zero_opacity(tf, 255.0, lo, hi),
                                  [True, True, False, True, False])
    eq7 = zero_opacity(TransferFunction(), 255.0, np.array([-5.0, 0.0]), np.array([0.0, 1.0]))
    np.testing.assert_array_equal(eq7, [True, False])


def test_skipping_turns_itself_off(llvm, write_grid, sparse, rng):
    dense = write_grid((rng.random((16, 16, 16)) * 200.0 + 1.0).astype(np.float32))
    off = mi.load_dict(scene_dict(volume_dict(dense))).integrator()
    assert off._plan.skip is None  # no empty cell: the plain kernel
    pre = mi.load_dict(scene_dict(volume_dict(sparse), correction="preintegrated",
                                  oversampling=2)).integrator()
    assert pre._plan.skip is None  # segments carry their front value across cells
    on = mi.load_dict(scene_dict(volume_dict(sparse))).integrator()
    assert on._plan.skip is not None


def test_macro_grid_follows_the_transfer_function(llvm, sparse):
    scene = mi.load_dict(scene_dict(volume_dict(sparse), correction="lacroute",
                                    oversampling=2, opacity_points=WINDOW))
    assert scene.integrator()._plan.skip.fraction > 0.3
    params = mi.traverse(scene)
    params["integrator.opacity_values"] = mi.Float([0.3, 0.9])  # air is no longer clear
    params.update()
    assert scene.integrator()._plan.skip is None
    fresh = mi.load_dict(scene_dict(volume_dict(sparse), correction="lacroute",
                                    oversampling=2, opacity_points="60 0.3 200 0.9",
                                    empty_space_skipping=False))
    # float32 control values round-tripped through traverse: equal to a float32 ulp
    np.testing.assert_allclose(render(scene), render(fresh), atol=1e-6)
