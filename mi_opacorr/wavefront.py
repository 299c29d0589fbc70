"""What ``mi.render`` does around an integrator's ``sample()``, for the passes that march
themselves: the tiled primal render and the differential passes (:mod:`mi_opacorr.integrator`)
and the bricked render (:mod:`mi_opacorr.bricks`). One wavefront of camera rays, in
Mitsuba's lane order (pixel by pixel, ``spp`` consecutive lanes each); the tiled order that
the primal render marches them in; the splat of one value per lane into the film and its
develop, bit for bit as Mitsuba's.
"""

from __future__ import annotations

import re

import drjit as dr
import mitsuba as mi


def camera_rays(scene: mi.Scene, sensor: mi.Sensor, seed: int, spp: int,
                aov_names: list[str]) -> tuple:
    """``(sampler, spp, ray, weight, pos)`` of one wavefront over the sensor's film (its AOV
    channels prepared). ADIntegrator's ``prepare`` and ``sample_rays`` are public helpers of
    Mitsuba's Python integrators that use nothing of their instance: borrowed unbound, not
    copied (imported here: Mitsuba's Python integrators need a variant to be imported)."""
    from mitsuba.python.ad.integrators.common import ADIntegrator

    sampler, spp = ADIntegrator.prepare(None, sensor, seed, spp, aov_names)
    ray, weight, pos = ADIntegrator.sample_rays(None, scene, sensor, sampler)
    return sampler, spp, ray, weight, pos


def splat(film: mi.Film, pos: mi.Point2f, value: mi.Spectrum, aovs: list, wavelengths,
           spp: int) -> mi.ImageBlock:
    """Put one sample per ray into a fresh image block of ``film`` (public API only: the
    channel layout ``R, G, B[, alpha], weight, AOVs`` of Mitsuba's films); the block."""
    block = film.create_block()
    block.set_coalesce(block.coalesce() and spp >= 4)
    if dr.all(mi.has_flag(film.flags(), mi.FilmFlags.Special)):
        block.put(pos, film.prepare_sample(value, wavelengths, block.channel_count(),
                                           weight=mi.Float(1.0), alpha=mi.Float(1.0)))
    else:
        block.put(pos, channels(film, value, aovs, wavelengths))
    film.put_block(block)
    return block


def channels(film: mi.Film, value: mi.Spectrum, aovs: list, wavelengths) -> list:
    """One sample's channels ``R, G, B[, alpha], weight, AOVs`` in an ordinary (not
    spectral-special) film: weight and alpha 1, as SamplingIntegrator::render puts them."""
    if mi.is_polarized:
        value = mi.unpolarized_spectrum(value)
    if mi.is_spectral:
        rgb = mi.spectrum_to_srgb(value, wavelengths)
    elif mi.is_monochromatic:
        rgb = mi.Color3f(value.x)
    else:
        rgb = value
    alpha = [mi.Float(1.0)] if mi.has_flag(film.flags(), mi.FilmFlags.Alpha) else []
    return [rgb.x, rgb.y, rgb.z, *alpha, mi.Float(1.0), *aovs]


def splat_each_pixel(film: mi.Film, pixel: mi.UInt32, values: list) -> mi.ImageBlock:
    """The block of one sample a pixel, ``pixel`` the crop's row-major index of each lane
    (every pixel once), put into ``film``: what ImageBlock.put stores for a box filter
    (the value times the filter's weight 1, weight 1), written by plain scatters where
    put's scatter-adds take ~5 ms a 512^2 frame here (atomics), into memory left
    uninitialized (every pixel is written: no memset). Only where
    :func:`splats_each_pixel`."""
    width, height = (int(c) for c in film.crop_size())
    count = len(values)
    storage = dr.empty(mi.Float, width * height * count)
    # one scatter of all channels (a second scatter into the same array would first launch
    # the kernel of the one before it, march included)
    dr.scatter(storage, mi.ArrayXf(values), pixel)
    block = mi.ImageBlock(mi.TensorXf(storage, (height, width, count)), film.crop_offset(),
                          film.rfilter())
    film.put_block(block)
    return block


def developed_each_pixel(film: mi.Film, pixel: mi.UInt32, values: list) -> mi.TensorXf:
    """The image ``film.develop()`` makes of :func:`splat_each_pixel`'s block of the same
    ``values``, scattered straight from them: every channel but the weight, whose value 1
    makes hdrfilm's division by it exact. Left lazy, it joins the kernel that computes the
    values (the march) instead of a develop kernel of its own, which gathers the block
    back (1-2 ms a 512^2 frame on AMD Zen 3, a tenth of a window preset's gray frame)."""
    width, height = (int(c) for c in film.crop_size())
    weight_channel = weight_channel_of(film)
    kept = values[:weight_channel] + values[weight_channel + 1:]
    image = dr.empty(mi.Float, width * height * len(kept))
    dr.scatter(image, mi.ArrayXf(kept), pixel)
    return mi.TensorXf(image, (height, width, len(kept)))


def splats_each_pixel(film: mi.Film, spp: int) -> bool:
    """One sample a pixel into an RGB(A) hdrfilm with a box filter and no border."""
    return spp == 1 and film.rfilter().is_box_filter() and develops_by_weight(film)


#: hdrfilm pixel formats whose develop() only divides by the weight (no colour conversion).
RGB_PIXEL_FORMATS = ("rgb", "rgba")


def develop(film: mi.Film, block: mi.ImageBlock) -> mi.TensorXf:
    """``film.develop()`` of a film that holds just ``block`` (splat right after
    ``prepare``), bit for bit: hdrfilm's arithmetic (each channel over the weight, a zero
    weight taken as 1) with the image written by a scatter. Dr.Jit writes a kernel's
    outputs with non-temporal stores, which next to gathers run about 10x slower on this
    machine (scripts/bench_develop.py): hdrfilm's develop, a gather kernel, takes ~6 ms a
    512^2 frame. Other films and formats: their own develop()."""
    if not develops_by_weight(film):
        return film.develop()
    tensor = block.tensor()
    height, width, channels = tensor.shape
    weight_channel = weight_channel_of(film)
    target = channels - 1  # every channel but the weight
    index = dr.arange(mi.UInt32, height * width * target)
    pixel = index // target
    channel = index - pixel * target
    source = pixel * channels + channel + dr.select(channel >= weight_channel, 1, 0)
    weight = dr.gather(mi.Float, tensor.array, pixel * channels + weight_channel)
    values = dr.gather(mi.Float, tensor.array, source)
    image = dr.zeros(mi.Float, height * width * target)
    dr.scatter(image, values / dr.select(weight == 0.0, 1.0, weight), index)
    return mi.TensorXf(image, (height, width, target))


def weight_channel_of(film: mi.Film) -> int:
    """The weight's channel in ``R, G, B[, alpha], weight, AOVs`` (:func:`channels`)."""
    return 4 if mi.has_flag(film.flags(), mi.FilmFlags.Alpha) else 3


def develops_by_weight(film: mi.Film) -> bool:
    """Whether ``film`` is an hdrfilm in an RGB(A) pixel format without a sampled border
    (its develop() then only divides by the weight; the format read from its to_string)."""
    if film.class_name() != "HDRFilm" or film.sample_border() or not mi.is_rgb:
        return False
    found = re.search(r"pixel_format = (\w+)", str(film))
    return found is not None and found.group(1) in RGB_PIXEL_FORMATS


# ---------------------------------------------------------------- the primal ray order

#: The primal render's ray order (:meth:`OpacorrIntegrator.render`, LLVM): packets of
#: ``PACKET_PIXELS`` x ``PACKET_PIXELS`` pixels (at spp 1, one AVX-512 packet of 16 lanes),
#: taken row by row inside ``TILE_PIXELS`` x ``TILE_PIXELS`` tiles, the tiles row by row.
#: Mitsuba's row order puts 16 pixels of one image row in a packet: along an oblique view
#: their samples spread over many more cache lines of the volume than a 4 x 4 block's
#: (``scripts/bench_user_path.py --rows`` measures the orders side by side).
PACKET_PIXELS = 4
TILE_PIXELS = 32

#: ADIntegrator.prepare refuses a wavefront of 2^32 lanes or more (Mitsuba's own render
#: splits it into passes).
MAX_WAVEFRONT = 2**32


def film_pixels(film: mi.Film) -> tuple[int, int]:
    """``(width, height)`` of the wavefront ``camera_rays`` makes (as ADIntegrator.prepare:
    the crop, plus the filter's border where the film samples it)."""
    size = film.crop_size()
    if film.sample_border():
        size += 2 * film.rfilter().border_size()
    return int(size[0]), int(size[1])


def tiled_pixel(q: mi.UInt32, width: int, height: int) -> mi.UInt32:
    """The row-major index of the pixel at position ``q`` of the tiled order, any size (the
    last band of tiles, the last tile of a band, the last packets of a tile are partial:
    every block before them is whole, hence the clamped divisions)."""
    packet, tile = PACKET_PIXELS, TILE_PIXELS
    ty = dr.minimum(q // (tile * width), (height - 1) // tile)  # band of tiles
    q = q - ty * (tile * width)
    band = dr.minimum(tile, height - ty * tile)  # rows in this band
    tx = dr.minimum(q // (tile * band), (width - 1) // tile)  # tile in the band
    q = q - tx * tile * band
    tile_width = dr.minimum(tile, width - tx * tile)
    py = dr.minimum(q // (packet * tile_width), (band - 1) // packet)  # row of packets
    q = q - py * packet * tile_width
    rows = dr.minimum(packet, band - py * packet)
    px = dr.minimum(q // (packet * rows), (tile_width - 1) // packet)  # packet in the row
    q = q - px * packet * rows
    columns = dr.minimum(packet, tile_width - px * packet)
    x = tx * tile + px * packet + q % columns
    y = ty * tile + py * packet + q // columns
    return y * width + x


def tile_order(width: int, height: int) -> mi.UInt32:
    """The pixels of a ``width`` x ``height`` film in the tiled order (row-major indices)."""
    return tiled_pixel(dr.arange(mi.UInt32, width * height), width, height)


def lanes_in_tiles(width: int, height: int, spp: int) -> mi.UInt32:
    """The wavefront lane (pixel-major, ``spp`` consecutive lanes a pixel) that each lane of
    the tiled order takes its ray from: a pixel's samples stay consecutive."""
    if spp == 1:
        return tile_order(width, height)
    q = dr.arange(mi.UInt32, width * height * spp)
    pixel = q // spp
    return tiled_pixel(pixel, width, height) * spp + (q - pixel * spp)


def tile_position(pixel: mi.UInt32, width: int, height: int) -> mi.UInt32:
    """The position in the tiled order of the pixel of row-major index ``pixel``: the inverse
    of :func:`tiled_pixel` (the blocks before a pixel's are whole, as there)."""
    packet, tile = PACKET_PIXELS, TILE_PIXELS
    y = pixel // width
    x = pixel - y * width
    ty, tx = y // tile, x // tile
    band = dr.minimum(tile, height - ty * tile)
    tile_width = dr.minimum(tile, width - tx * tile)
    ly, lx = y - ty * tile, x - tx * tile
    py, px = ly // packet, lx // packet
    rows = dr.minimum(packet, band - py * packet)
    columns = dr.minimum(packet, tile_width - px * packet)
    return (ty * (tile * width) + tx * tile * band + py * packet * tile_width
            + px * packet * rows + (ly - py * packet) * columns + (lx - px * packet))


def positions_in_tiles(width: int, height: int, spp: int) -> mi.UInt32:
    """The position in the tiled order of each wavefront lane: the inverse permutation of
    :func:`lanes_in_tiles`."""
    lane = dr.arange(mi.UInt32, width * height * spp)
    if spp == 1:
        return tile_position(lane, width, height)
    pixel = lane // spp
    return tile_position(pixel, width, height) * spp + (lane - pixel * spp)


def scattered(position: mi.UInt32, value):
    """``value`` (a Dr.Jit array or struct, one entry a lane) with lane ``i`` moved to
    ``position[i]``, by scatters that join the kernel computing ``value``: one kernel fewer
    than gathering them into place (a kernel of their own, whose outputs Dr.Jit writes with
    non-temporal stores, :func:`develop`); the frame's time is the same within noise
    (scripts/bench_frame_cost.py, ``gathered`` columns). A literal stays as it is."""
    fields = getattr(type(value), "DRJIT_STRUCT", None)
    if fields is not None:
        moved = type(value)()
        for name in fields:
            setattr(moved, name, scattered(position, getattr(value, name)))
        return moved
    if not dr.is_array_v(value):
        return value  # a Python number
    if dr.depth_v(value) > 1:
        return type(value)(*(scattered(position, entry) for entry in value))
    if value.state == dr.VarState.Literal:
        return value
    moved = dr.empty(type(value), dr.width(position))
    dr.scatter(moved, value, position)
    return moved


def permute(lanes: mi.UInt32, *values) -> tuple:
    """Each value (a Dr.Jit array or struct of one entry a lane) in the order ``lanes``
    (the values evaluated first, in one kernel: gathers read memory)."""
    dr.eval(*values)
    return tuple(dr.gather(type(v), v, lanes) for v in values)


def render_in_tiles(march_rays, scene: mi.Scene, sensor: mi.Sensor, seed: int, spp: int,
                    aov_names: list[str], jitter: bool, developed: bool = True,
                    evaluate: bool = True, develop_in_march: bool = True,
                    rays_scattered: bool = True) -> mi.TensorXf:
    """A primal render with Mitsuba's camera rays, sampler draws and film, the rays marched
    in the tile order (:func:`lanes_in_tiles`): ``march_rays(ray, sampler, offset) -> (L, T)``
    (``offset``: the jitter draws as ``sample()`` would make them, in Mitsuba's lane order,
    or None); channels R, G, B and the opacity ``1 - T`` (``developed`` False: the film
    keeps the block, an empty tensor is returned; Mitsuba's ``develop``). One sample a
    pixel, the image is scattered beside the block by the march's kernel
    (:func:`developed_each_pixel`; ``develop_in_march`` False: developed from the block
    after it, as benchmarks compare; ``rays_scattered`` False: the rays gathered into the
    tile order by a kernel of their own, :func:`scattered`)."""
    film = sensor.film()
    with dr.suspend_grad():
        sampler, spp, ray, weight, pos = camera_rays(scene, sensor, seed, spp, aov_names)
        ray = mi.Ray3f(ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths)
        offset = [sampler.next_1d()] if jitter else []
        width, height = film_pixels(film)
        lanes = lanes_in_tiles(width, height, spp)
        each_pixel = splats_each_pixel(film, spp)
        if rays_scattered:  # into the tile order by the camera rays' own kernel
            position = positions_in_tiles(width, height, spp)
            ray, weight, *offset = (scattered(position, v) for v in (ray, weight, *offset))
            if not each_pixel:
                pos = scattered(position, pos)
        else:
            ray, weight, pos, *offset = permute(lanes, ray, weight, pos, *offset)
        L, T = march_rays(ray, sampler, offset[0] if offset else None)
        value, aovs = mi.Spectrum(L) * weight, [1.0 - T]
        if each_pixel:
            values = channels(film, value, aovs, ray.wavelengths)
            block = splat_each_pixel(film, lanes, values)
        else:
            block = splat(film, pos, value, aovs, ray.wavelengths, spp)
        if not developed:
            return mi.TensorXf()
        if each_pixel and develop_in_march:
            image = developed_each_pixel(film, lanes, values)
        else:
            image = develop(film, block)
        if evaluate:
            dr.eval(image)
        return image
