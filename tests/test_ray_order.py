"""The primal render's tiled ray order (``ray_order``, :mod:`mi_opacorr.wavefront`): a
permutation of Mitsuba's lanes that leaves every pixel its rays and random numbers, so the
image equals Mitsuba's own row-order render."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import empty_cornered_raw

from mi_opacorr import load_volume, wavefront
from mi_opacorr.volume_scenes import volume_scene

#: Float32 rounding of values <= 1 computed in another order: a wider filter than the box
#: adds a pixel's neighbouring samples in the order of the lanes; film.bitmap() converts to
#: XYZ on the CPU where develop() does in a kernel.
ROUNDING_ATOL = 1e-6

pytestmark = pytest.mark.usefixtures("llvm")  # the tiled order is the LLVM variants'

DIMS = (20, 18, 22)
RESOLUTION = (37, 23)  # odd sizes: partial tiles and packets on both axes


def tiled_by_loops(width: int, height: int) -> list[int]:
    """The tiled order written out as nested loops (the reference for tile_order)."""
    packet, tile = wavefront.PACKET_PIXELS, wavefront.TILE_PIXELS
    order = []
    for ty in range(0, height, tile):
        for tx in range(0, width, tile):
            for py in range(ty, min(ty + tile, height), packet):
                for px in range(tx, min(tx + tile, width), packet):
                    order += [y * width + x
                              for y in range(py, min(py + packet, height))
                              for x in range(px, min(px + packet, width))]
    return order


@pytest.mark.parametrize("width, height", [(37, 23), (64, 64), (1, 5), (70, 33)])
def test_tile_order_matches_the_loops(width, height):
    order = np.asarray(wavefront.tile_order(width, height))
    assert order.tolist() == tiled_by_loops(width, height)


@pytest.mark.parametrize("width, height, spp", [(37, 23, 1), (64, 64, 1), (1, 5, 2),
                                                 (70, 33, 3), (5, 6, 4)])
def test_positions_invert_the_lanes(width, height, spp):
    """The camera rays are scattered to their positions in the tiled order: each lane's
    position holds the lane the tiled order takes (every partial block included)."""
    lanes = np.asarray(wavefront.lanes_in_tiles(width, height, spp))
    positions = np.asarray(wavefront.positions_in_tiles(width, height, spp))
    assert np.array_equal(positions[lanes], np.arange(width * height * spp))


def test_scattered_moves_each_lane_and_keeps_literals():
    position = mi.UInt32([2, 0, 1])
    ray = mi.Ray3f(mi.Point3f([1, 2, 3], 0, [4, 5, 6]), mi.Vector3f(0, 0, 1))
    moved = wavefront.scattered(position, ray)
    assert np.asarray(moved.o.x).tolist() == [2, 3, 1]
    assert np.asarray(moved.o.z).tolist() == [5, 6, 4]
    assert moved.o.y.state == moved.d.z.state == mi.Float(0).state  # literals stay literal


def test_a_pixels_samples_stay_consecutive():
    lanes = np.asarray(wavefront.lanes_in_tiles(5, 6, 4))
    assert sorted(lanes.tolist()) == list(range(5 * 6 * 4))
    pixels = lanes.reshape(-1, 4)
    assert np.all(pixels == pixels[:, :1] + np.arange(4))
    assert np.all(pixels[:, 0] % 4 == 0)


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    """Random 8-bit data with an empty corner (skipped macro cells)."""
    path = empty_cornered_raw(tmp_path_factory.mktemp("order"), DIMS, 17, (12, 10))
    return load_volume(path, dims=DIMS, dtype="uint8")


def render(volume, order: str, spp: int = 1, view: str = "30,20", fov=None, **parameters):
    scene = volume_scene(volume, view, RESOLUTION, fov, ray_order=order, **parameters)
    return np.asarray(mi.render(mi.load_dict(scene), spp=spp, seed=5))


CONFIGURATIONS = {
    "newman gray": {"correction": "newman", "oversampling": 3},
    "lacroute shaded": {"correction": "lacroute", "oversampling": 2, "transfer": "shaded"},
    "preintegrated": {"correction": "preintegrated", "oversampling": 2},
    "jitter": {"correction": "exact", "oversampling": 2, "jitter": True},
    "termination": {"correction": "geometric", "oversampling": 2,
                    "termination_threshold": 0.5, "max_value": 60.0},
}


@pytest.mark.parametrize("name", list(CONFIGURATIONS))
def test_tiles_give_mitsubas_image_bit_for_bit(volume, name):
    parameters = CONFIGURATIONS[name]
    spp = 4 if parameters.get("jitter") else 1  # jitter: every pixel's own 4 draws
    tiles = render(volume, "tiles", spp, **parameters)
    rows = render(volume, "rows", spp, **parameters)
    assert tiles.shape == (RESOLUTION[1], RESOLUTION[0], 4)
    assert np.any(tiles[..., 3] > 0.1)  # the volume is in the picture
    np.testing.assert_array_equal(tiles, rows)


@pytest.mark.parametrize("spp", [1, 3])
def test_rays_scattered_or_gathered_into_the_tiles_alike(volume, spp):
    """The camera rays scattered into the tiled order by their own kernel (the default) or
    gathered by a kernel after it (the lever benchmarks compare): the same image."""
    images = []
    for scattered in (True, False):
        scene = mi.load_dict(volume_scene(volume, "30,20", RESOLUTION, 40.0, jitter=True,
                                          correction="exact", oversampling=2))
        scene.integrator()._rays_scattered = scattered
        images.append(np.asarray(mi.render(scene, spp=spp, seed=3)))
    np.testing.assert_array_equal(*images)


def test_perspective_and_crop(volume):
    """A perspective camera and a cropped film: the wavefront covers the crop only."""
    images = {}
    for order in ("tiles", "rows"):
        scene = volume_scene(volume, "-z", RESOLUTION, 40.0, ray_order=order)
        scene["sensor"]["film"].update(crop_offset_x=5, crop_offset_y=3, crop_width=21,
                                       crop_height=17)
        images[order] = np.asarray(mi.render(mi.load_dict(scene), seed=2))
    assert images["tiles"].shape == (17, 21, 4)
    np.testing.assert_array_equal(images["tiles"], images["rows"])


def test_gaussian_filter_within_rounding(volume):
    images = {}
    for order in ("tiles", "rows"):
        scene = volume_scene(volume, "+x", RESOLUTION, None, ray_order=order)
        scene["sensor"]["film"]["rfilter"] = {"type": "gaussian"}
        images[order] = np.asarray(mi.render(mi.load_dict(scene), spp=2, seed=1))
    np.testing.assert_allclose(images["tiles"], images["rows"], rtol=0,
                               atol=ROUNDING_ATOL)


def test_scene_around_the_volume_keeps_mitsubas_order(volume, monkeypatch):
    """With a nested integrator (random numbers per lane) or samples_per_pass, Mitsuba
    renders the frame; the volume alone is tiled."""
    calls = []
    tiled = wavefront.lanes_in_tiles
    monkeypatch.setattr(wavefront, "lanes_in_tiles", lambda *a: calls.append(a) or tiled(*a))
    scene = volume_scene(volume, "-z", RESOLUTION)
    scene["floor"] = {"type": "rectangle", "to_world": mi.ScalarTransform4f().translate(
        [0.0, 0.0, -2.0]).scale(5.0)}
    scene["integrator"]["nested"] = {"type": "direct"}
    assert np.all(np.isfinite(np.asarray(mi.render(mi.load_dict(scene)))))
    scene = volume_scene(volume, "-z", RESOLUTION)
    scene["integrator"]["samples_per_pass"] = 1
    assert np.all(np.isfinite(np.asarray(mi.render(mi.load_dict(scene)))))
    assert calls == []
    mi.render(mi.load_dict(volume_scene(volume, "-z", RESOLUTION)))
    assert calls == [(*RESOLUTION, 1)]


def test_unknown_order_is_one_line(volume):
    with pytest.raises(ValueError, match=r"unknown ray_order 'zigzag'.*tiles, rows"):
        mi.load_dict(volume_scene(volume, "-z", RESOLUTION, ray_order="zigzag"))


@pytest.mark.parametrize("pixel_format, channels", [("rgb", 4), ("rgba", 5), ("xyz", 4)])
def test_the_film_holds_the_image(volume, pixel_format, channels):
    """The tiled render's block is the film's: film.bitmap() (what film.write() saves) and
    a second develop() give the returned image (xyz: the film's own develop)."""
    scene = volume_scene(volume, "30,20", RESOLUTION)
    scene["sensor"]["film"]["pixel_format"] = pixel_format
    scene = mi.load_dict(scene)
    image = np.asarray(mi.render(scene))
    film = scene.sensors()[0].film()
    assert image.shape[2] == channels
    np.testing.assert_array_equal(np.asarray(film.develop()), image)
    # film.bitmap() converts to XYZ on the CPU (Bitmap.convert), develop() in a kernel
    bitmap_atol = 0.0 if pixel_format.startswith("rgb") else ROUNDING_ATOL
    np.testing.assert_allclose(np.asarray(film.bitmap()), image, rtol=0, atol=bitmap_atol)
    rows = volume_scene(volume, "30,20", RESOLUTION, ray_order="rows")
    rows["sensor"]["film"]["pixel_format"] = pixel_format
    np.testing.assert_array_equal(np.asarray(mi.render(mi.load_dict(rows))), image)


def test_undeveloped_render_leaves_the_block_in_the_film(volume):
    """develop=False (as Mitsuba's render takes it): an empty tensor returned, the image
    written into the film's block alone, and the film's develop() gives the developed one
    (the image the tiled render otherwise scatters in the march's own kernel)."""
    scene = mi.load_dict(volume_scene(volume, "30,20", RESOLUTION))
    image = np.asarray(mi.render(scene))
    scene.sensors()[0].film().clear()
    undeveloped = scene.integrator().render(scene, scene.sensors()[0], develop=False)
    assert np.asarray(undeveloped).size == 0
    np.testing.assert_array_equal(np.asarray(scene.sensors()[0].film().develop()), image)
