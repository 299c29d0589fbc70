r"""Self-shadowing of the shaded transfer function: the delta lights seen through the volume.

``self_shadows = exact``: each sample of the shaded march marches toward each delta light
(:func:`mi_opacorr.march.transmittance` with :func:`shadow_plan`: steps of ``shadow_step``
unit steps, the first half a step from the sample, one sample a step under Lacroute's
correction to its length, ``a' = 1 - (1 - a)^shadow_step``) and that light's irradiance is
multiplied by the transmittance. Its cost grows with the samples times the steps to the
light.

``self_shadows = light_volume``: per directional light a transmittance grid
(:class:`LightVolume`) at :data:`LIGHT_VOLUME_DOWNSAMPLE` times coarser than the volume,
each of its points marched toward the light once as ``exact`` does (deep-shadow-map style,
Hadwiger et al. 2006), looked up trilinearly (cell-centred, clamped) once a unit step, at
the middle of its samples (:data:`LOOKUP_ONCE_A_STEP`), for all of them. Built
at the first render that needs it and rebuilt when the light's direction, the transfer
function or the data change. Point and spot lights take ``exact``.

Both are constants in the differential passes (the shadows are not differentiated). The
float64 twin of the march is :mod:`mi_opacorr.twin.march`.
"""

from __future__ import annotations

from collections.abc import Callable

import drjit as dr
import mitsuba as mi
import numpy as np

from . import march
from .frozen_march import same_objects
from .grid import Grid
from .lookup import written

#: The light volume's points per voxel of the grid, per axis: half the resolution.
LIGHT_VOLUME_DOWNSAMPLE = 2

#: The first shadow sample lies half a step from the shaded sample (a midpoint rule: the
#: sample's own step is left out, as a ray's first sample sees nothing in front of it).
SHADOW_SAMPLE_OFFSET = 0.5

#: ``shadow(p, w, dist, light, active) -> T``: the transmittance from world points ``p``
#: toward delta light number ``light`` along ``w`` (``dist``: the light's distance, inf for
#: a sun), for the ``active`` lanes.
Shadow = Callable[..., mi.Float]


def shadow_plan(plan: march.Plan, shadow_step: float) -> march.Plan:
    """The self-shadow march: the render's grid and empty space, ``shadow_step`` unit steps
    a step, one sample a step corrected to the step's length, no termination threshold
    (:func:`mi_opacorr.march.transmittance` stops at its own)."""
    if shadow_step == 1.0:
        def correct(alphas):
            return alphas
    else:
        def correct(alphas):  # Lacroute's correction to shadow_step unit steps
            return [1.0 - dr.power(1.0 - dr.clip(a, 0.0, 1.0), shadow_step) for a in alphas]
    out = march.Plan(plan.grid, plan.unit_step * shadow_step, 1, SHADOW_SAMPLE_OFFSET,
                     False, 1.0, False, correct, None)
    out.skip, out.visible = plan.skip, plan.visible
    return out


def light_volume_resolution(resolution: tuple[int, int, int]) -> tuple[int, int, int]:
    """Points of the light volume per axis (x, y, z): at least 2 where the grid has 2."""
    return tuple(max(min(n, 2), -(-n // LIGHT_VOLUME_DOWNSAMPLE)) for n in resolution)


#: A light point's transmittance in a light face word: 16-bit fixed point (T lies in
#: [0, 1], so a stored value is off by at most 2^-17 = 7.6e-6; the coarse lattice's own
#: error against ``exact`` is about 100 times that on the foot).
LIGHT_FIELD_BITS = 16
LIGHT_FIELD_SCALE = (1 << LIGHT_FIELD_BITS) - 1

#: The light volumes are looked up once a unit step, at the middle of its N samples, and
#: that transmittance lights all N (the lattice is 2 voxels apart: the samples of a step lie
#: within a quarter of its cell). Measured (bench_self_shadows, its
#: ``light_volume_per_sample`` row): the same error against ``exact`` as a lookup a sample,
#: at lower cost from N = 2.
LOOKUP_ONCE_A_STEP = True

#: Bytes of the largest light face table built (8 a light point: 1 a voxel at the default
#: downsample): up to 512^3 (128 MiB a light); larger grids look the float lattice up
#: (a quarter of the memory, 8 reads a lookup instead of 2).
LIGHT_FACE_WORDS_MAX_BYTES = 256 << 20


class LightVolume:
    """The transmittance toward one directional light on a lattice over the grid's box
    (cell-centred in the box's local frame), looked up trilinearly, clamped at the outer
    points. Stored as *light face words* where they fit (:data:`LIGHT_FACE_WORDS_MAX_BYTES`;
    JIT variants): per lattice point one 64-bit word of the 4 values ``(x, y + ey, z + ez)``
    in 16-bit fixed point, so a lookup is two reads (the faces at ``x0`` and ``x0 + 1``,
    side by side) instead of the float texture's 8, which took a third of a shaded frame."""

    def __init__(self, grid: Grid, toward_light: tuple[float, float, float],
                 transmittance: Callable[[mi.Ray3f], mi.Float]) -> None:
        self.grid = grid
        self.toward_light = toward_light
        self.resolution = light_volume_resolution(grid.resolution)
        mx, my, mz = self.resolution
        i = dr.arange(mi.UInt32, mx * my * mz)
        local = [(mi.Float(c) + 0.5) / m for c, m in
                 ((i % mx, mx), ((i // mx) % my, my), (i // (mx * my), mz))]
        to_world = np.linalg.inv(grid.to_local)
        p = mi.Point3f(*(sum(float(to_world[r, c]) * local[c] for c in range(3))
                         + float(to_world[r, 3]) for r in range(3)))
        with dr.suspend_grad():
            T = transmittance(mi.Ray3f(p, mi.Vector3f(*toward_light)))
            dr.eval(T)
        self.faces, self.texture = None, None
        if not dr.is_jit_v(mi.Float) or 8 * mx * my * mz > LIGHT_FACE_WORDS_MAX_BYTES:
            self.texture = mi.Texture3f(mi.TensorXf(T, shape=(mz, my, mx, 1)),
                                        filter_mode=dr.FilterMode.Linear,
                                        wrap_mode=dr.WrapMode.Clamp)
        else:
            self.faces = light_face_words(T, self.resolution)

    def lookup(self, g: mi.Point3f, active=True) -> mi.Float:
        """The transmittance at grid coordinates ``g`` (voxel centres at integers; 0 where
        not ``active``)."""
        n = self.grid.resolution
        if self.texture is not None:
            local = mi.Point3f(*((g[a] + 0.5) / n[a] for a in range(3)))
            return self.texture.eval(local, active)[0]
        mx, my, _ = self.resolution
        lower, upper, f = lattice_cell(g, n, self.resolution)
        row = mx * (lower[1] + my * lower[2])
        faces = [dr.gather(mi.UInt64, self.faces, x + row, active)
                 for x in (lower[0], upper[0])]
        field = [light_fields(face) for face in faces]
        along_x = [dr.fma(f[0], field[1][k] - field[0][k], field[0][k]) for k in range(4)]
        along_y = [dr.fma(f[1], along_x[k + 1] - along_x[k], along_x[k]) for k in (0, 2)]
        # inactive lanes gathered 0 in every field: their T is 0
        return dr.fma(f[2], along_y[1] - along_y[0], along_y[0]) * (1.0 / LIGHT_FIELD_SCALE)


def lattice_cell(g: mi.Point3f, n: tuple, m: tuple) -> tuple[list, list, list]:
    """The lattice cell (lower and upper points per axis, clamped) and the fractions within
    it of grid coordinates ``g``: ``m`` points per axis cell-centred on the box of ``n``
    voxels, clamped at the outer points (as a clamped linear texture). Signed integers:
    AVX2 converts them to and from floats in one instruction, unsigned ones in several."""
    lower, upper, fraction = [], [], []
    for a in range(3):
        u = dr.clip((g[a] + 0.5) * (m[a] / n[a]) - 0.5, 0.0, m[a] - 1.0)
        c = dr.minimum(mi.Int32(u), max(m[a] - 2, 0))  # u >= 0: truncation is floor
        lower.append(mi.UInt32(c))
        upper.append(mi.UInt32(dr.minimum(c + 1, m[a] - 1)))
        fraction.append(u - mi.Float(c))
    return lower, upper, fraction


def light_fields(face: mi.UInt64) -> list:
    """A light face word's 4 transmittances in stored units (fields 0..3), decoded from its
    two 32-bit halves (AVX2 shifts 64-bit lanes at half the rate)."""
    halves = [mi.UInt32(face), mi.UInt32(face >> 32)]
    return [mi.Float(mi.Int32((half >> shift) & LIGHT_FIELD_SCALE))
            for half in halves for shift in (0, LIGHT_FIELD_BITS)]


def light_face_words(T: mi.Float, resolution: tuple[int, int, int]) -> mi.UInt64:
    """Per lattice point (x fastest) the 64-bit word of the transmittances at
    ``(x, y + ey, z + ez)`` (clamped into the lattice) in field ``ey + 2 ez``, 16-bit fixed
    point."""
    mx, my, mz = resolution
    stored = mi.UInt32(dr.round(dr.clip(T, 0.0, 1.0) * LIGHT_FIELD_SCALE))
    i = dr.arange(mi.UInt32, mx * my * mz)
    x, y, z = i % mx, (i // mx) % my, i // (mx * my)
    out = mi.UInt64(0)
    for ez in (0, 1):
        for ey in (0, 1):
            at = x + mx * (dr.minimum(y + ey, my - 1) + my * dr.minimum(z + ez, mz - 1))
            field = mi.UInt64(dr.gather(mi.UInt32, stored, at))
            out |= field << (LIGHT_FIELD_BITS * (ey + 2 * ez))
    return written(out, mx * my * mz)


def direction_of(emitter: mi.Emitter) -> tuple[float, float, float]:
    """The unit direction toward a directional emitter (one evaluation, a Python tuple)."""
    it = dr.zeros(mi.Interaction3f)
    ds, _ = emitter.sample_direction(it, mi.Point2f(0.5), False)
    return tuple(float(dr.slice(c)) for c in ds.d)


class SelfShadows:
    """The integrator's self-shadowing: its mode and step, and the light volumes built for
    the current transfer function and data (keyed by the light's direction)."""

    def __init__(self, mode: str, shadow_step: float) -> None:
        self.mode = mode
        self.shadow_step = shadow_step
        self._volumes: dict[tuple, LightVolume] = {}
        self.prepared: list[LightVolume] = []  # the last prepare's, for a frozen march

    def forget(self) -> None:
        """The transfer function or the data changed: every light volume is stale."""
        self._volumes, self.prepared = {}, []

    def prepare(self, plan: march.Plan, directional: list, march_toward) -> list:
        """The light volumes of the directional lights, built where missing (outside any
        symbolic loop: a build evaluates its own kernel)."""
        if self.mode != "light_volume":
            return []
        toward = self._toward(plan, march_toward)
        volumes = []
        for emitter in directional:
            key = direction_of(emitter)
            if key not in self._volumes:
                self._volumes[key] = LightVolume(plan.grid, key, toward)
            volumes.append(self._volumes[key])
        if not same_objects(self.prepared, volumes):
            self.prepared = volumes  # kept while the same: a frozen march's walk reads it
        return self.prepared

    def shadow(self, plan: march.Plan, directional: list, march_toward) -> Shadow | None:
        """The :data:`Shadow` of this trace (None: ``off``). ``march_toward(plan, ray)``
        marches a shadow ray with ``plan``."""
        if self.mode == "off":
            return None
        # a frozen march's recording reads nothing back (the lights' directions): it takes
        # the volumes the render prepared before it (mi_opacorr.frozen_march walks them)
        volumes = (self.prepared if dr.flag(dr.JitFlag.FreezingScope) else
                   self.prepare(plan, directional, march_toward))
        toward = self._toward(plan, march_toward)

        def shadow(p, w, dist, light, active=True):
            if light < len(volumes):
                # from p, not the sample's own grid point: measured faster (that one would
                # stay live across the shading)
                return volumes[light].lookup(plan.grid.world_to_grid(p), active)
            return toward(mi.Ray3f(p, w, dist), active)

        # directional lights 0 .. looked_up - 1: their volumes looked up once a unit step
        shadow.looked_up = len(volumes) if LOOKUP_ONCE_A_STEP else 0
        return shadow

    def _toward(self, plan: march.Plan, march_toward):
        step = shadow_plan(plan, self.shadow_step)
        return lambda ray, active=True: march_toward(step, ray, active=active)
