r"""Light through the volume: opacorr traces the scene's light paths itself.

In a scene with shapes (``scene_light = paths``, the default there) each camera path is
traced as Mitsuba's ``path`` and ``prb.py`` trace it: at every surface the BSDF is sampled
and an emitter is sampled (next-event estimation), the two combined by multiple importance
sampling (power heuristic), Russian roulette from ``rr_depth`` on, at most ``max_depth``
vertices (both read from the nested integrator, as it would use them). Every segment of the
path, camera ray or bounce, is marched through the volume up to its first surface with the
render's own march (:func:`mi_opacorr.march.primal`),

    L += beta L_segment,   beta *= T_segment,

so the volume is seen in mirrors and through glass, and every shadow ray's contribution is
multiplied by the volume's transmittance along it (:func:`mi_opacorr.march.transmittance`:
the same corrected voxel step, opacity only, stopped at T <= 1e-4): the volume shadows the
surfaces from every kind of emitter. The opacity AOV is that of the camera segment,
``1 - T + T coverage`` (coverage 1 where the camera ray hits a surface or an environment
emitter is there). Differentiable renders differentiate the camera segment and every shadow
ray's transmittance (the paths replayed with the same random numbers,
:func:`mi_opacorr.march.transmittance_adjoint`); the volume seen along a bounce (in a
mirror) is a constant there.

The nested integrator's own ``sample`` is not called in this mode: it chooses the depths and
the light transport (``path``, ``prb``); ``direct``, ``aov`` and other kinds keep the
composite (:mod:`mi_opacorr.surfaces`).
"""

from __future__ import annotations

import re
from collections.abc import Callable

import drjit as dr
import mitsuba as mi

#: Mitsuba's ``max_depth = -1``: no limit (its path integrator stores it as 2^32 - 1).
UNLIMITED_DEPTH = 2**32 - 1

#: Mitsuba's default ``rr_depth`` (path, prb).
DEFAULT_RR_DEPTH = 5

#: Russian roulette's largest survival probability, as Mitsuba's path and prb.py.
RR_MAX_PROBABILITY = 0.95

#: The path-tracing integrators' depths as their ``to_string`` shows them
#: (``PathIntegrator[ max_depth = 6, rr_depth = 5 ]``, prb.py's ``max_depth = 6``).
_DEPTH = re.compile(r"\b(max_depth|rr_depth)\s*=\s*(-?\d+)")

#: Nested integrators whose light transport opacorr traces in their place.
PATH_TRACERS = ("PathIntegrator", "PRBIntegrator", "BasicPRBIntegrator")


def path_depths(nested: mi.SamplingIntegrator) -> tuple[int, int] | None:
    """``(max_depth, rr_depth)`` of a path-tracing nested integrator (``path``, ``prb``,
    ``prb_basic``), or None for any other kind (its render is composited behind the
    volume)."""
    text = str(nested)
    if not any(text.startswith(name) or type(nested).__name__ == name
               for name in PATH_TRACERS):
        return None
    depths = dict(_DEPTH.findall(text))
    max_depth = int(depths.get("max_depth", -1))
    rr_depth = int(depths.get("rr_depth", DEFAULT_RR_DEPTH))
    return (UNLIMITED_DEPTH if max_depth < 0 else max_depth), rr_depth


def mis_weight(pdf_a, pdf_b):
    """The power heuristic of two sampling densities (as prb.py's, detached): 0 where it is
    not finite (a grazing area-light direction's density overflows: inf / inf)."""
    a2 = dr.square(dr.detach(pdf_a))
    w = a2 / (a2 + dr.square(dr.detach(pdf_b)))
    return dr.detach(dr.select(dr.isfinite(w), w, 0.0))


def coverage(scene: mi.Scene, si: mi.SurfaceInteraction3f) -> mi.Float:
    """1 where a camera ray meets a surface or an environment emitter, else 0 (as Mitsuba's
    path integrator's valid rays)."""
    if scene.environment() is not None:
        return mi.Float(1.0)
    return dr.select(si.is_valid(), 1.0, 0.0)


@dr.syntax
def trace(scene: mi.Scene, sampler: mi.Sampler, ray: mi.Ray3f, active: mi.Bool,
          depths: tuple[int, int], segment: Callable, transmittance: Callable,
          on_shadow: Callable | None = None) -> tuple:
    """``(L, A, dL)``: the radiance of each camera path through the scene and the volume, the
    camera segment's opacity and what ``on_shadow`` returned summed over the path.
    ``segment(ray, t_cut, active) -> (L, T)`` marches the volume in front of ``t_cut``;
    ``transmittance(ray, active) -> T`` along a shadow ray; ``on_shadow(ray, active, c) ->
    Spectrum`` (the differential passes) sees each shadow ray and its contribution ``c``
    (None: ``dL`` is 0 and traces nothing)."""
    max_depth, rr_depth = depths
    bsdf_ctx = mi.BSDFContext()
    ray = mi.Ray3f(dr.detach(ray))
    depth = mi.UInt32(0)
    L = mi.Spectrum(0.0)
    dL = mi.Spectrum(0.0)
    A = mi.Float(0.0)
    β = mi.Spectrum(1.0)
    η = mi.Float(1.0)
    active = mi.Bool(active)
    prev_si = dr.zeros(mi.SurfaceInteraction3f)
    prev_bsdf_pdf = mi.Float(1.0)
    prev_bsdf_delta = mi.Bool(True)

    while dr.hint(active, label="opacorr_paths"):
        si = scene.ray_intersect(ray, ray_flags=mi.RayFlags.All, coherent=(depth == 0))
        t_cut = dr.select(si.is_valid(), si.t, dr.inf)
        L_seg, T_seg = segment(ray, t_cut, active)
        L += β * L_seg
        A = dr.select(depth == 0, (1.0 - T_seg) + T_seg * coverage(scene, si), A)
        β *= T_seg
        bsdf = si.bsdf(ray)

        # emission met by the BSDF-sampled ray, weighted against the emitter sample
        ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
        mis = mis_weight(prev_bsdf_pdf, scene.pdf_emitter_direction(prev_si, ds,
                                                                    ~prev_bsdf_delta))
        L += β * mis * ds.emitter.eval(si, active)

        active_next = active & (depth + 1 < max_depth) & si.is_valid()

        # next-event estimation: the shadow ray passes the surfaces and the volume
        active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), True, active_em)
        active_em &= ds.pdf != 0.0
        shadow = si.spawn_ray(ds.d)
        shadow.maxt = ds.dist * (1.0 - mi.math.ShadowEpsilon)
        T_shadow = transmittance(shadow, active_em)
        wo = si.to_local(ds.d)
        bsdf_value_em, bsdf_pdf_em = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
        mis_em = dr.select(ds.delta, 1.0, mis_weight(ds.pdf, bsdf_pdf_em))
        shadowed = dr.select(active_em, β * mis_em * T_shadow * bsdf_value_em * em_weight, 0.0)
        L += shadowed
        if dr.hint(on_shadow is not None, mode="scalar"):
            dL += on_shadow(shadow, active_em, dr.detach(shadowed))

        bsdf_sample, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(),
                                               sampler.next_2d(), active_next)
        ray = si.spawn_ray(si.to_world(bsdf_sample.wo))
        η *= bsdf_sample.eta
        β *= bsdf_weight
        prev_si = dr.detach(si, True)
        prev_bsdf_pdf = bsdf_sample.pdf
        prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)

        β_max = dr.max(β)
        active_next &= β_max != 0.0
        # Russian roulette (the survival probability cancels η² to stay unitless)
        rr_prob = dr.minimum(β_max * dr.square(η), RR_MAX_PROBABILITY)
        rr_active = depth >= rr_depth
        β[rr_active] *= dr.rcp(rr_prob)
        rr_continue = sampler.next_1d() < rr_prob
        active_next &= ~rr_active | rr_continue
        depth[si.is_valid()] += 1
        active = active_next
    return L, A, dL
