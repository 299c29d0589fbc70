r"""The volume as a Mitsuba medium (:monosp:`opacorr_medium`), for ``volpath`` and ``prbvolpath``.

The same grid and transfer function as the integrator (every ``opacorr`` property that is not
about rays or shading: ``volume``, ``max_value``, ``opacity_points``, ``transfer_function``,
``window_low``/``window_high``, ``unit_step``, ...) become a heterogeneous medium with

    sigma_t(x) = -ln(1 - a(x)) / unit_step,   sigma_s = albedo sigma_t,

the continuous limit of Lacroute's correction: a path of length ``L`` through constant
opacity ``a`` per unit step keeps ``(1 - a)^(L / unit_step)`` of its light, at any step.
Mitsuba's ``volpath`` then gives multiple scattering (``albedo`` > 0, the ``phase`` child:
isotropic by default) from the same data and transfer function. Opacities are clamped to
``1 - 1e-6`` (an opaque voxel: ``sigma_t`` = 13.8 / unit_step). The majorant is one global
maximum (Mitsuba's delta tracking): dense bone means many null collisions.

What it does not do: emission (the integrator's ``C`` of Eq 7 or a colour transfer function;
media here only absorb and scatter), the per-voxel corrections (``newman``, ``exact``,
``geometric``: they belong to a fixed-step march, not to a continuous medium), shading, and
derivatives (not traversed as differentiable). Put it inside a shape with a ``null`` BSDF
whose box is the volume's (a ``cube`` spans [-1, 1]^3 where the grid spans [0, 1]^3: scale
and translate accordingly); ``intersect_aabb`` is the grid's own box.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from . import transfer
from .classification import classifier

#: Mitsuba variant this module's plugin class was defined for (registration reloads it).
VARIANT = mi.variant()

#: Name under which the medium is registered.
PLUGIN_NAME = "opacorr_medium"

#: The largest opacity the medium turns into an extinction (a = 1 has sigma_t = inf).
MAX_OPACITY = 1.0 - 1e-6

#: The medium's own properties; every other one goes to the volume's opacorr integrator.
MEDIUM_KEYS = ("albedo", "sample_emitters")

#: Values of the transfer function's data range at which the majorant looks for its maximum
#: (besides the control points: a piecewise-linear function peaks at one of those).
MAJORANT_SAMPLES = 4097


def extinction(a, unit_step: float):
    """``-ln(1 - a) / unit_step``: Lacroute's continuous limit (Dr.Jit or numpy)."""
    if isinstance(a, np.ndarray | float):
        return -np.log1p(-np.minimum(a, MAX_OPACITY)) / unit_step
    return -dr.log(1.0 - dr.minimum(a, MAX_OPACITY)) / unit_step


class OpacorrMedium(mi.Medium):
    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        from .integrator import OpacorrIntegrator  # the medium reads the volume as it does
        if "volume" not in props:
            raise ValueError("opacorr_medium: no volume; nest the grid as <volume "
                             "type=\"gridvolume\" name=\"volume\"> or <texture "
                             "type=\"opacorr_grid\" name=\"volume\">")
        inner = mi.Properties("opacorr")
        for key in props.keys():
            phase = key != "volume" and props.type(key) == mi.Properties.Type.Object
            if key not in MEDIUM_KEYS and not phase:  # the phase function is the medium's
                inner[key] = props[key]
        self.volume_integrator = OpacorrIntegrator(inner)
        self.albedo = mi.Color3f(props.get("albedo", 0.0))
        self.m_is_homogeneous = False
        self.m_has_spectral_extinction = False
        v = self.volume_integrator
        self.unit_step = v.unit_step
        self.majorant = float(extinction(self._largest_opacity(), self.unit_step))

    def _largest_opacity(self) -> float:
        v = self.volume_integrator
        tf = v._tf
        xs = np.linspace(0.0, v.grid.value_max(), MAJORANT_SAMPLES)
        if tf.opacity is not None:
            xs = np.concatenate([xs, [x for x, _ in tf.opacity]])
        return float(transfer.evaluate(tf, xs, v.max_value)[0].max())

    def opacity(self, p: mi.Point3f) -> mi.Float:
        """The transfer function's opacity per unit step at world points."""
        v = self.volume_integrator
        constants = v._constants(attached=False)
        data = v.grid.data()
        model = dataclasses.replace(v._model(), shaded=False, segment_domain=None)
        return classifier(model, v.grid, data, constants)(v.grid.world_to_grid(p), None)[0]

    def get_majorant(self, mei: mi.MediumInteraction3f, active: mi.Bool = True):
        return mi.UnpolarizedSpectrum(self.majorant)

    def get_scattering_coefficients(self, mei: mi.MediumInteraction3f, active: mi.Bool = True):
        sigma_t = mi.UnpolarizedSpectrum(extinction(self.opacity(mei.p), self.unit_step))
        sigma_s = sigma_t * mi.UnpolarizedSpectrum(self.albedo)
        sigma_n = mi.UnpolarizedSpectrum(self.majorant) - sigma_t
        return sigma_s, sigma_n, sigma_t

    def intersect_aabb(self, ray: mi.Ray3f):
        """``(hit, mint, maxt)`` of the grid's box along the ray."""
        grid = self.volume_integrator.grid
        o, d = grid.ray_to_grid(ray)
        t0, t1 = grid.box_interval(o, d)
        return t1 >= dr.maximum(t0, 0.0), t0, t1

    def traverse(self, callback: mi.TraversalCallback) -> None:
        pass  # not differentiable (see the module docstring)

    def to_string(self) -> str:
        return (f"OpacorrMedium[sigma_t = -ln(1 - a) / {self.unit_step:g}, "
                f"majorant = {self.majorant:g}]")
