"""What turns a sample's data value into opacity and colour: the transfer functions.

- ``gray`` (paper Eq. 7): ``C = a = clip(D / M, 0, 1)``;
- ``shaded`` (paper Eq. 8): the same opacity, colour from Blinn–Phong reflection
  (:mod:`mi_opacorr.shading`) with the data gradient as the normal, lit by the scene's
  emitters;
- the pre-integration table (:mod:`mi_opacorr.preintegration`): opacity and emission of a
  whole segment between two samples.

A classifier is built once per trace (:func:`classifier`) and called per sample as
``classify(g, t) -> (a, C)`` at grid point ``g`` and ray parameter ``t``. Only what the scene
uses is traced: no gradient without lights, one gradient scheme, directional lights once per
ray, positional lights per sample. The float64 twin is :mod:`mi_opacorr.twin.shading`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import drjit as dr
import mitsuba as mi

from . import preintegration, shading
from .grid import Grid, device_array, gather


@dataclasses.dataclass
class Constants:
    """Transfer-function constants of one trace: Python floats (literals in the primal
    kernel) or the traversed Dr.Jit values (attached in the differential passes).
    ``opacity_values``/``color_values``: the control values of a piecewise-linear transfer
    function (a list of floats / of RGB triples), or None for Eq 7."""

    inv_max: object
    ambient: object
    diffuse: object
    specular: object
    base_color: object
    opacity_values: list | None = None
    color_values: list | None = None


@dataclasses.dataclass(frozen=True)
class Model:
    """What a trace's transfer function is, fixed at load: the lighting model, the gradient
    scheme and the constants that are never differentiated."""

    shaded: bool
    gradient: str
    gradient_step: float
    shininess: float
    two_sided: bool
    # |grad D|^2 below which a normal has no direction (shading.ZERO_GRADIENT per unit step)
    min_gradient_sq: float
    # data values of the transfer function's control points (None: Eq 7's ramp)
    opacity_x: tuple | None = None
    color_x: tuple | None = None
    # preintegrated through a transfer function: (x0, 1 / (x1 - x0)), the domain of its
    # table; samples then carry the normalized value s instead of an opacity
    segment_domain: tuple | None = None


def piecewise_linear(xs: tuple, ys: list, s):
    """The piecewise-linear function through ``(xs[i], ys[i])`` at ``s``, constant beyond the
    end points: ``ys[0] + sum_i (ys[i+1] - ys[i]) clip((s - xs[i]) / (xs[i+1] - xs[i]), 0, 1)``,
    one clipped ramp per segment (the number of points is fixed at trace time). ``ys`` holds
    floats, RGB colours or Dr.Jit values (differentiable control values)."""
    value = ys[0] + 0.0 * s  # broadcast to the samples' width and type
    for i in range(len(xs) - 1):
        w = dr.clip((s - xs[i]) * (1.0 / (xs[i + 1] - xs[i])), 0.0, 1.0)
        value = dr.fma(w, ys[i + 1] - ys[i], value)
    return value


#: Transfer functions with more control points than this are evaluated from a table of
#: TF_TABLE_SIZE entries (one gather pair per sample) instead of one ramp per segment:
#: measured by scripts/bench_transfer.py (engine 256^2, lacroute N = 2, termination off),
#: direct ramps for 4 and 16 points cost 1.04x and 1.16x an Eq 7 render, the table for 17, 64
#: and 200 points 1.11x, 1.17x and 1.22x (figures/bench_transfer.csv).
TF_DIRECT_MAX_POINTS = 16

#: Entries of the table of a long transfer function over its domain (the lookup's error on a
#: peak 2 % of the range wide: 0.011 max, 2.6e-6 mean; bench_transfer.csv).
TF_TABLE_SIZE = 4096


def tabulate(xs: tuple, ys: list, size: int = TF_TABLE_SIZE):
    """The piecewise-linear function sampled at ``size`` points over ``[xs[0], xs[-1]]``, as a
    Dr.Jit array (differentiable in ``ys``): the table :func:`lookup` reads."""
    grid = xs[0] + dr.arange(mi.Float, size) * ((xs[-1] - xs[0]) / (size - 1))
    table = piecewise_linear(xs, ys, grid)
    if isinstance(table, mi.Color3f):  # flat r, g, b per entry, for one packet gather
        flat = dr.zeros(mi.Float, 3 * size)
        index = dr.arange(mi.UInt32, size)
        for c in range(3):
            dr.scatter(flat, table[c], 3 * index + c)
        table = flat
    return table


def lookup(xs: tuple, table, value, rgb: bool):
    """Linear interpolation in a :func:`tabulate` table (constant beyond the ends)."""
    size = dr.width(table) // (3 if rgb else 1)
    x = dr.clip((value - xs[0]) * ((size - 1) / (xs[-1] - xs[0])), 0.0, size - 1.0)
    i = dr.minimum(mi.UInt32(x), size - 2)
    f = x - mi.Float(i)
    kind = mi.Color3f if rgb else mi.Float
    return dr.lerp(dr.gather(kind, table, i), dr.gather(kind, table, i + 1), f)


def evaluate(xs: tuple, values, value, rgb: bool = False):
    """A transfer function at ``value``: direct ramps from the list of control values, or a
    lookup where ``values`` is a :func:`tabulate` table (see :data:`TF_DIRECT_MAX_POINTS`)."""
    if isinstance(values, list):
        return piecewise_linear(xs, values, value)
    return lookup(xs, values, value, rgb)


def transfer(model: Model, constants: Constants, value, a_max: float) -> tuple:
    """``(a, C)`` of a data value: the transfer function's opacity and colour where it has
    control points, Eq 7's ``clip(D / M, 0, 1)`` for whichever it lacks."""
    ramp = dr.clip(value * constants.inv_max, 0.0, a_max)  # Eq 7: a = C = clip(D / M)
    a, color = ramp, ramp
    if model.segment_domain is not None:  # the table's coordinate, not an opacity
        x0, inverse_range = model.segment_domain
        a = dr.clip((value - x0) * inverse_range, 0.0, 1.0)
    elif model.opacity_x is not None:
        a = dr.clip(evaluate(model.opacity_x, constants.opacity_values, value), 0.0, a_max)
    if model.color_x is not None:
        color = evaluate(model.color_x, constants.color_values, value, rgb=True)
    return a, color


#: ``classify(g, t) -> (a, C)``: grid point and ray parameter -> opacity and colour. A
#: classifier may also have ``classify.voxel(points, ts) -> [(a, C), ...]``, the N samples
#: of one unit step at once (the shaded one with light volumes: one lookup a step).
Classify = Callable[..., tuple]


def classifier(model: Model, grid: Grid, data, constants: Constants, *, scene=None, ray=None,
               packed=None, a_max: float = 1.0, on_no_lights=None, shadow=None,
               lazy: bool = False) -> Classify:
    """``classify(g, t) -> (a, C)`` for this trace: opacity ``clip(D / M, 0, a_max)``
    (``a_max < 1`` only in the differential passes) and colour ``a`` (gray) or the shaded
    colour (``packed``: the ``grid`` scheme's ``[D, gradient]`` table; ``shadow``: a
    :data:`mi_opacorr.self_shadows.Shadow` that attenuates each delta light; ``lazy``: a
    shaded sample's gradient and lighting only where its opacity is not 0, in a branch that
    a packet of transparent samples jumps over: the primal, where the grid reads its value
    first, :meth:`~mi_opacorr.grid.Grid.reads_value_first`; the same floats)."""
    plain = model.opacity_x is None and model.color_x is None  # Eq 7: today's kernel
    if not model.shaded:
        def classify_gray(g, t):
            a = dr.clip(grid.trilinear(data, g) * constants.inv_max, 0.0, a_max)
            return a, a

        def classify_transfer(g, t):
            return transfer(model, constants, grid.trilinear(data, g), a_max)

        return classify_gray if plain else classify_transfer
    directional, positional = scene_lights(scene)
    if not directional and not positional:
        if on_no_lights is not None:
            on_no_lights()

        def classify_ambient(g, t):
            # the product is formed here, not once per ray, so that in forward mode it lies
            # inside the loop's AD scope (in the primal it folds to a literal)
            value = grid.trilinear(data, g)
            if plain:
                a = dr.clip(value * constants.inv_max, 0.0, a_max)
                return a, constants.base_color * constants.ambient
            a, color = transfer(model, constants, value, a_max)
            base = constants.base_color * color if model.color_x is not None \
                else constants.base_color
            return a, base * constants.ambient

        return classify_ambient
    return _shaded(model, grid, data, constants, ray, packed, a_max, directional, positional,
                   shadow, lazy)


def _shaded(model: Model, grid: Grid, data, constants: Constants, ray, packed, a_max: float,
            directional: list, positional: list, shadow=None, lazy: bool = False) -> Classify:
    """The Blinn–Phong classifier of a lit scene (``shadow``: each light's irradiance times
    the volume's transmittance toward it, detached)."""
    it = dr.zeros(mi.Interaction3f)
    it.p = ray.o
    it.time = ray.time
    view = -ray.d
    fixed_lights = [(w, E, shading.half_vector(w, view))
                    for w, E in (light_at(emitter, it) for emitter in directional)]

    def opacity_and_base(value) -> tuple:
        """A sample's opacity and Blinn–Phong base colour (the transfer function's colour)."""
        if model.opacity_x is None and model.color_x is None:
            return dr.clip(value * constants.inv_max, 0.0, a_max), constants.base_color
        a, color = transfer(model, constants, value, a_max)
        return a, constants.base_color * color if model.color_x is not None \
            else constants.base_color

    def classify_shaded(g, t, shared=None):
        if lazy and shadow is None and grid.reads_value_first(model.gradient, packed):
            # the gradient and the lighting only where a lane's sample is visible: a packet
            # whose samples are all transparent (a = 0 adds exactly nothing) jumps over them
            value, gradient = grid.value_then_gradient(data, g, packed)
            a, base = opacity_and_base(value)
            color = dr.if_stmt((), a > 0.0, lambda: lit(gradient(), base, a, t, shared),
                               lambda: dr.zeros(mi.Spectrum), label="opacorr_visible")
            return a, color
        value, world_gradient = grid.value_and_gradient(data, g, model.gradient, packed,
                                                        model.gradient_step)
        a, base = opacity_and_base(value)
        return a, lit(world_gradient, base, a, t, shared)

    def lit(world_gradient, base, a, t, shared):
        """The sample's Blinn–Phong colour with the gradient's normal."""
        normal = shading.outward_normal(world_gradient, model.min_gradient_sq)
        lights = list(fixed_lights)
        if positional or shadow is not None:
            at = dr.zeros(mi.Interaction3f)
            at.p = ray(t)
            at.time = ray.time
        if positional:
            lights += [light_at(emitter, at) for emitter in positional]
        if shadow is not None:
            lights = shadowed(lights, shadow, at, positional, a > 0.0, shared)
        return shading.blinn_phong(normal, view, lights, base, constants.ambient,
                                   constants.diffuse, constants.specular, model.shininess,
                                   model.two_sided)

    looked_up = getattr(shadow, "looked_up", 0)
    if looked_up:
        def classify_voxel(points, ts):
            # the light volumes looked up once a unit step, at its samples' middle (what
            # march.voxel calls where a classifier has it)
            at = ray(0.5 * (ts[0] + ts[-1]))
            with dr.suspend_grad():
                shared = {k: dr.detach(shadow(at, None, None, k)) for k in range(looked_up)}
            return [classify_shaded(g, t, shared) for g, t in zip(points, ts, strict=True)]

        classify_shaded.voxel = classify_voxel
    return classify_shaded


def shadowed(lights: list, shadow, at: mi.Interaction3f, positional: list,
             visible: mi.Bool, shared: dict | None = None) -> list:
    """``lights`` (directional ones first, then ``positional``) with each irradiance times
    the transmittance from ``at`` toward its light (a constant for the derivatives), looked
    up or marched only for ``visible`` samples (opacity > 0: the others add nothing);
    ``shared``: lights' transmittances already looked up for the sample's unit step."""
    n_directional = len(lights) - len(positional)
    out = []
    for index, (w, E, *half) in enumerate(lights):
        if shared and index in shared:
            out.append((w, E * shared[index], *half))
            continue
        if index < n_directional:
            dist = mi.Float(dr.inf)
        else:
            ds, _ = positional[index - n_directional].sample_direction(at, mi.Point2f(0.5),
                                                                       False)
            dist = ds.dist
        with dr.suspend_grad():
            T = dr.detach(shadow(at.p, w, dist, index, visible))
        out.append((w, E * T, *half))
    return out


def scene_lights(scene: mi.Scene) -> tuple[list, list]:
    """The scene's delta emitters, split into directional and positional (point, spot) ones:
    what lights the volume. Area and environment emitters light the surfaces only (through
    the nested integrator, :mod:`mi_opacorr.surfaces`), where they are seen or reflected."""
    directional, positional = [], []
    for emitter in scene.emitters():
        flags = emitter.flags()
        if mi.has_flag(flags, mi.EmitterFlags.DeltaDirection):
            directional.append(emitter)
        elif mi.has_flag(flags, mi.EmitterFlags.DeltaPosition):
            positional.append(emitter)
    return directional, positional


def light_at(emitter: mi.Emitter, it: mi.Interaction3f) -> tuple:
    """(direction towards the light, irradiance) of a delta emitter seen from ``it``."""
    ds, irradiance = emitter.sample_direction(it, mi.Point2f(0.5), True)
    return ds.d, irradiance


class TransferTable:
    """The pre-integration table through a transfer function: ``(alpha, mean colour)`` of
    segments ``unit_step / N`` long over front x back values normalized to the function's
    domain ``[x0, x1]`` (uniform grid, bilinear lookup), built in float64 by
    :func:`mi_opacorr.preintegration.transfer_table` (rebuilt when the function changes)."""

    def __init__(self, classify_np, domain: tuple[float, float], oversampling: int,
                 resolution: int, gray: bool) -> None:
        self.resolution = resolution
        self.domain = domain
        self.gray = gray  # one emission channel (no colour transfer function)
        table = preintegration.transfer_table(classify_np, 1.0 / oversampling, resolution)
        self.table = device_array(table.reshape(-1, 4))

    def segment(self, s_front: mi.Float, s_back: mi.Float) -> tuple:
        """``(alpha, I)`` of the segment between normalized values (``I`` RGB unless
        gray)."""
        last = self.resolution - 1.0
        v = bilinear(self.table, self.resolution, s_front * last, s_back * last, 4)
        if self.gray:
            return v[0], v[0] * v[1]
        return v[0], v[0] * mi.Color3f(v[1], v[2], v[3])


class PreintegrationTable:
    """The ``(alpha, mean colour)`` table of segments ``unit_step / N`` long, on the device,
    and its bilinear lookup at the warped coordinates ``1 - (1 - s)^(1/3)``."""

    def __init__(self, oversampling: int, resolution: int) -> None:
        self.resolution = resolution
        table = preintegration.table(1.0 / oversampling, resolution)
        self.table = device_array(table.reshape(-1, 2))

    def segment(self, s_front: mi.Float, s_back: mi.Float) -> tuple[mi.Float, mi.Float]:
        """``(alpha, I)`` of the segment from ``s_front`` to ``s_back`` (normalized
        values)."""
        last = self.resolution - 1.0
        x_front, x_back = ((1.0 - dr.cbrt(1.0 - s)) * last for s in (s_front, s_back))
        v = bilinear(self.table, self.resolution, x_front, x_back, 2)
        return v[0], v[0] * v[1]  # the table holds (alpha, mean colour I / alpha)


def bilinear(table, resolution: int, x_front, x_back, width: int):
    """Bilinear lookup in a square ``resolution^2`` table of ``width`` floats per entry at
    table coordinates ``x_front`` (rows) and ``x_back`` (columns), in [0, resolution - 1]."""
    last = resolution - 1.0
    index = mi.UInt32(0)
    frac = []
    for x, stride in ((x_front, resolution), (x_back, 1)):
        x0 = dr.minimum(dr.floor(x), last - 1.0)
        frac.append(x - x0)
        index += mi.UInt32(x0) * stride
    f_front, f_back = frac
    v0 = dr.lerp(gather(table, index, width), gather(table, index + 1, width), f_back)
    v1 = dr.lerp(gather(table, index + resolution, width),
                 gather(table, index + resolution + 1, width), f_back)
    return dr.lerp(v0, v1, f_front)
