"""Differentiable rendering of the ``opacorr`` integrator: path replay (as Mitsuba's ``prb``).

:func:`render` is ``render_forward``/``render_backward``: a primal pass without AD gives each
ray's radiance and opacity, then :func:`replay` re-marches the ray with
:func:`mi_opacorr.march.adjoint`, every voxel recomputed under AD from the grid data and the
traversed transfer parameters and its share of the derivative propagated at once, so memory
does not grow with the number of steps. Behind a nested integrator (composite or traced
light paths) what lies behind the camera segment is a constant.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi

from . import light_paths, march, surfaces, wavefront
from .classification import classifier

#: Upper clamp of sample opacities in the differential passes only: 1 - 2^-24, the largest
#: float32 below 1. Lacroute's ``1 - (1 - a)^(1/N)`` and the pre-integration warp
#: ``(1 - s)^(1/3)`` have infinite slopes at 1, so their derivatives are taken there.
DIFFERENTIAL_A_MAX = 1.0 - 2.0**-24


def render(integrator, mode: dr.ADMode, scene: mi.Scene, sensor, seed: int, spp: int,
           grad_in=None):
    """Path replay: a primal pass without AD gives each ray's radiance and opacity, then
    :func:`mi_opacorr.march.adjoint` re-marches the ray and differentiates one voxel at a
    time, so memory does not grow with the ray length."""
    if integrator.grid.scalar:
        raise RuntimeError("opacorr: differentiable rendering needs a JIT variant "
                           "(llvm_ad_rgb or cuda_ad_rgb), not " + mi.variant())
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    integrator._prepare_light(scene)
    film = sensor.film()
    with dr.suspend_grad():
        sampler, spp, ray, weight, pos = wavefront.camera_rays(scene, sensor, seed, spp,
                                                               integrator.aov_names())

        def develop(value, aovs):
            # as SamplingIntegrator::render: the ray weight scales the colour, not the AOV;
            # the nested integrator's AOVs are constants (derivative 0)
            aovs = aovs + [mi.Float(0.0)] * (len(integrator.aov_names()) - len(aovs))
            wavefront.splat(film, pos, value, aovs, ray.wavelengths, spp)
            return film.develop()

        δL, δA = None, None
        if mode == dr.ADMode.Backward:
            δL, δA = _ray_adjoints(develop, dr.width(ray), weight, grad_in)
            film.clear()
        paths = sampler.clone()  # the primal's random numbers, for the shadow replay
        # forward: the shadow march's tangents before the camera replay's propagation
        # clears the parameters' own
        seeds = forward_tangents(integrator) if mode == dr.ADMode.Forward else None
        L, _, aovs = integrator.sample(scene, sampler.clone(), ray, None, mi.Bool(True))
        dL, dA = replay(integrator, mode, scene, sampler, ray, L, aovs[0], δL, δA)
        dL += replay_shadows(integrator, mode, scene, paths, ray, δL, seeds)
        if mode == dr.ADMode.Forward:
            return develop(dL * weight, [dA])
        dr.eval()
        return None


def replay(integrator, mode: dr.ADMode, scene, sampler, ray, L, opacity_aov, δL, δA) -> tuple:
    """The adjoint march with every voxel recomputed under AD from the grid data and the
    traversed transfer parameters: each correction is differentiated as evaluated."""
    forward = mode == dr.ADMode.Forward
    data = integrator.grid.data()
    nested = integrator._nested_for(scene)  # its radiance is a constant behind the volume
    t_cut = None if nested is None else surfaces.first_surface(scene, ray, mi.Bool(True))
    with dr.resume_grad():  # the constants and the grid scheme's table carry AD
        constants = integrator._constants(attached=True)
        packed = None
        grid = integrator.grid
        if integrator._shaded and integrator.gradient == "grid" and not grid.compact:
            packed = grid.pack_value_gradient_jit(data)
        classify = integrator._classifier(scene, ray, constants, data, packed,
                                          DIFFERENTIAL_A_MAX)
        opacity = integrator._opacity(constants, data, DIFFERENTIAL_A_MAX)
        if forward:
            forward_constants(constants, packed)
    return march.adjoint(integrator._plan, forward, classify, opacity, sampler, ray, L,
                         opacity_aov, δL, δA, mi.Bool(True), t_cut, nested is not None)


def _ray_adjoints(develop, width: int, weight, grad_in) -> tuple:
    """Adjoint radiance and opacity per ray: the image adjoint ``grad_in`` pulled back
    through the splatting and the film's weight division."""
    with dr.resume_grad():
        L1 = dr.full(mi.Spectrum, 1.0, width)
        A1 = dr.ones(mi.Float, width)
        dr.enable_grad(L1, A1)
        image = develop(L1 * weight, [A1])
        dr.set_grad(image, grad_in)
        dr.enqueue(dr.ADMode.Backward, image)
        dr.traverse(dr.ADMode.Backward)
        return dr.grad(L1), dr.grad(A1)


def replay_shadows(integrator, mode: dr.ADMode, scene, sampler, ray, δL,
                   seeds: dict | None = None) -> mi.Spectrum:
    """Traced light paths (:mod:`mi_opacorr.light_paths`): the paths again with the primal's
    random numbers, each shadow ray's transmittance replayed under AD
    (:func:`mi_opacorr.march.transmittance_adjoint`): a contribution ``c = c0 T`` changes by
    ``c d ln T``. Forward: that change per ray (``seeds``: :func:`forward_tangents`);
    backward: ``δL . c`` into ``ln T``. Zero where opacorr composites (nothing traced)."""
    depths = integrator._path_depths(integrator._nested_for(scene))
    if depths is None:
        return mi.Spectrum(0.0)
    forward = mode == dr.ADMode.Forward
    grid = integrator.grid
    model = dataclasses.replace(integrator._model(), shaded=False)

    def attached():
        # built where it is used, in the shadow loop's body: from a loop nested in another,
        # derivatives reach the traversed constants only through reads made there
        # (backward: gathers; forward: local copies seeded with the constants' tangents)
        with dr.resume_grad():
            constants = integrator._constants(attached=True, gathered=True)
            if seeds is not None:
                constants = seeded(constants, seeds)
            data = grid.data()
            return (classifier(model, grid, data, constants, a_max=DIFFERENTIAL_A_MAX),
                    integrator._opacity(constants, data, DIFFERENTIAL_A_MAX))

    plan = integrator._plan
    offset = [None]  # the shadow ray's jitter, drawn as the primal draws it, for its replay

    def transmittance(shadow, active):
        offset[0] = sampler.next_1d(active) if plan.jitter else None
        return integrator._shadow_march(plan, shadow, sampler, active, True, offset[0])

    def on_shadow(shadow, active, c):
        if forward:
            return c * march.transmittance_adjoint(plan, True, attached, sampler, shadow,
                                                   active, offset=offset[0])
        march.transmittance_adjoint(plan, False, attached, sampler, shadow, active,
                                    dr.sum(mi.Spectrum(δL) * c), offset[0])
        return mi.Spectrum(0.0)

    with dr.suspend_grad():
        _, _, dL = light_paths.trace(
            scene, sampler, ray, mi.Bool(True), depths,
            lambda r, t_cut, a: integrator._segment(scene, sampler, r, a, t_cut),
            transmittance, on_shadow)
    return dL


def forward_constants(constants, packed=None) -> None:
    """Forward mode: the derivatives of what is computed outside a replay's loop must exist
    before it (forward propagation may not cross into the loop's isolated AD scope)."""
    tf_values = [v for values in (constants.opacity_values, constants.color_values)
                 if values is not None
                 for v in (values if isinstance(values, list) else [values])]
    dr.forward_to(constants.inv_max, *([] if packed is None else [packed]), *tf_values,
                  flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)


def forward_tangents(integrator) -> dict:
    """Forward mode: the tangents of the shadow march's constants (``inv_max`` and a short
    opacity function's control values), propagated from the parameters outside the loops."""
    keep_inputs = dr.ADFlag.ClearEdges | dr.ADFlag.ClearInterior | dr.ADFlag.AllowNoGrad
    with dr.resume_grad():  # the parameters keep their tangents for the camera replay
        constants = integrator._constants(attached=True)
        values = constants.opacity_values
        short = isinstance(values, list)
        tangents = dr.forward_to(constants.inv_max, *(values if short else []),
                                 flags=keep_inputs)
        tangents = list(tangents) if isinstance(tangents, tuple) else [tangents]
        out = {"inv_max": tangents[0]}
        if short:
            out["opacity_values"] = tangents[1:]
        dr.eval(out)
    return out


def seeded(constants, seeds: dict):
    """``constants`` with ``inv_max`` (and the opacity control values) as new AD inputs of
    the same values whose tangents are ``seeds``: a forward derivative inside a nested loop
    starts from there."""
    def local(value, tangent):
        copy = type(value)(dr.detach(value))
        dr.enable_grad(copy)
        dr.set_grad(copy, tangent)
        return copy

    changes = {"inv_max": local(constants.inv_max, seeds["inv_max"])}
    if "opacity_values" in seeds:
        changes["opacity_values"] = [local(v, t) for v, t in zip(
            constants.opacity_values, seeds["opacity_values"], strict=True)]
    return dataclasses.replace(constants, **changes)
