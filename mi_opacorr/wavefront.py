"""What ``mi.render`` does around an integrator's ``sample()``, for the passes that call
``sample()`` themselves: the differential passes (:mod:`mi_opacorr.integrator`) and the
bricked render (:mod:`mi_opacorr.bricks`). One wavefront of camera rays, in Mitsuba's lane
order (pixel by pixel, ``spp`` consecutive lanes each), and the splat of one value per lane
into the film.
"""

from __future__ import annotations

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
           spp: int) -> None:
    """Put one sample per ray into a fresh image block of ``film`` (public API only: the
    channel layout ``R, G, B[, alpha], weight, AOVs`` of Mitsuba's films)."""
    block = film.create_block()
    block.set_coalesce(block.coalesce() and spp >= 4)
    weight, alpha = mi.Float(1.0), mi.Float(1.0)
    if dr.all(mi.has_flag(film.flags(), mi.FilmFlags.Special)):
        block.put(pos, film.prepare_sample(value, wavelengths, block.channel_count(),
                                           weight=weight, alpha=alpha))
    else:
        if mi.is_polarized:
            value = mi.unpolarized_spectrum(value)
        if mi.is_spectral:
            rgb = mi.spectrum_to_srgb(value, wavelengths)
        elif mi.is_monochromatic:
            rgb = mi.Color3f(value.x)
        else:
            rgb = value
        alpha_channel = [alpha] if mi.has_flag(film.flags(), mi.FilmFlags.Alpha) else []
        block.put(pos, [rgb.x, rgb.y, rgb.z, *alpha_channel, weight, *aovs])
    film.put_block(block)


# ---------------------------------------------------------------- the primal ray order

#: The primal render's ray order (:meth:`OpacorrIntegrator.render`, LLVM): packets of
#: ``PACKET_PIXELS`` x ``PACKET_PIXELS`` pixels (at spp 1, one AVX-512 packet of 16 lanes),
#: taken row by row inside ``TILE_PIXELS`` x ``TILE_PIXELS`` tiles, the tiles row by row.
#: Mitsuba's row order puts 16 pixels of one image row in a packet: along an oblique view
#: their samples spread over many more cache lines of the volume than a 4 x 4 block's
#: (scripts/bench_ray_order.py measures the orders side by side).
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


def permute(lanes: mi.UInt32, *values) -> tuple:
    """Each value (a Dr.Jit array or struct of one entry a lane) in the order ``lanes``
    (the values evaluated first, in one kernel: gathers read memory)."""
    dr.eval(*values)
    return tuple(dr.gather(type(v), v, lanes) for v in values)
