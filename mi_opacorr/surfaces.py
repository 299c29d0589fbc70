r"""The volume inside a Mitsuba scene: the nested integrator, the first surface, the composite.

Each camera ray finds its first surface (``scene.ray_intersect_preliminary``), the volume is
marched only in front of it (:mod:`mi_opacorr.march`, ``t_cut``), and what the nested
integrator returns for the same ray is composited behind the volume's transmittance,

    L = L_volume + T L_nested,   A = (1 - T) + T coverage_nested,

``coverage_nested`` 1 where the nested integrator's sample is valid (a surface, or an
environment emitter) and 0 elsewhere. The nested integrator is any Mitsuba sampling
integrator (``path``, ``direct``, ``aov``, ``prb``, ...), nested as Mitsuba's ``aov`` and
``moment`` nest theirs: a child ``<integrator>`` or the dict key ``nested``. It is called
once per ray after the march (inside the loop it would be inlined into the loop's body).
A scene with shapes or an environment emitter and no nested integrator gets Mitsuba's
default, ``path`` (:data:`DEFAULT_NESTED`); a scene with neither traces none of this.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

#: The dict key of the nested integrator (an unnamed XML child arrives as ``_arg_<i>``).
NESTED_KEY = "nested"

#: Key prefix of the children written without a name in XML (Mitsuba's parser).
UNNAMED_PREFIX = "_arg_"

#: What renders the surfaces and the environment of a scene that nests no integrator:
#: Mitsuba's own default integrator (``mi.load_file`` without an ``<integrator>``).
DEFAULT_NESTED = {"type": "path"}

#: Prefix of the messages about the nested integrator.
PREFIX = "opacorr: nested integrator"


def read_nested(props: mi.Properties) -> mi.SamplingIntegrator | None:
    """The one nested sampling integrator of ``props`` (key ``nested`` or an unnamed child),
    or None; anything else nested there is refused in one line. Only those keys are read:
    Mitsuba reports every other property nobody read (a misspelt name)."""
    keys = [key for key in props.keys()
            if key == NESTED_KEY or (key.startswith(UNNAMED_PREFIX)
                                     and props.type(key) == mi.Properties.Type.Object)]
    if not keys:
        return None
    if len(keys) > 1:
        raise ValueError(f"{PREFIX}: {len(keys)} objects are nested (keys {', '.join(keys)}); "
                         f"nest one <integrator>, e.g. type=\"path\" (an 'aov' integrator "
                         f"can hold several)")
    key = keys[0]
    nested = props.get(key)
    if getattr(nested, "is_opacorr", False):
        raise ValueError(f"{PREFIX}: an 'opacorr' is nested in 'opacorr'; a scene renders one "
                         f"volume: nest the integrator of the surfaces, e.g. type=\"path\"")
    if not isinstance(nested, mi.SamplingIntegrator):
        name = type(nested).__name__ if isinstance(nested, mi.Object) else repr(nested)
        raise ValueError(f"{PREFIX}: '{key}' must be a sampling integrator, e.g. <integrator "
                         f"type=\"path\"/> (the volume is the child named \"volume\"), "
                         f"got {name}")
    return nested


def needs_surfaces(scene: mi.Scene) -> bool:
    """Whether a scene has anything besides the volume to render: shapes or an environment
    emitter (fixed at trace time: a scene with neither traces no intersection)."""
    return len(scene.shapes()) > 0 or scene.environment() is not None


def first_surface(scene: mi.Scene, ray: mi.Ray3f, active: mi.Bool) -> mi.Float | None:
    """Distance to the first surface along each ray (inf where it misses), or None where the
    scene has no shapes (nothing to intersect)."""
    if len(scene.shapes()) == 0:
        return None
    hit = scene.ray_intersect_preliminary(mi.Ray3f(ray), active=active)
    return dr.select(hit.is_valid(), hit.t, dr.inf)


def nested_sample(nested: mi.SamplingIntegrator, scene: mi.Scene, sampler: mi.Sampler,
                  ray: mi.RayDifferential3f, medium, active: mi.Bool) -> tuple:
    """``(L, coverage, aovs)`` of the nested integrator for the camera rays. Python
    integrators (``prb``, ...) override ``sample`` with another signature: the base class's
    entry point calls every kind the same way."""
    L, valid, aovs = mi.SamplingIntegrator.sample(nested, scene, sampler, ray, medium, active)
    return mi.Spectrum(L), dr.select(valid, 1.0, 0.0), list(aovs)


def composite(L_volume, T: mi.Float, L_nested: mi.Spectrum, coverage: mi.Float) -> tuple:
    """The volume in front of the nested integrator's radiance and coverage: ``(L, A)``."""
    return mi.Spectrum(L_volume) + T * L_nested, (1.0 - T) + T * coverage
