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
