r"""Float64 twin of :mod:`mi_opacorr.march` and of the whole integrator: sampling along
clipped rays, correction, front-to-back compositing
:math:`I = \sum_i C_i a_i \prod_{j<i} (1 - a_j)`, and :func:`render_rays`, ray casting of a
grid along world rays with the gray or shaded transfer function."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import preintegration
from .corrections import correct
from .grid import (
    Grid,
    index_gradient_grid,
    index_gradient_sample,
    unit_box_interval,
    world_gradient,
)
from .shading import Shading, blinn_phong, lights_at, outward_normal
from .transfer import classify


def composite(colors: np.ndarray, alphas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Front-to-back compositing along axis 0: returns ``(I, accumulated opacity)``."""
    T = np.cumprod(np.concatenate([np.ones_like(alphas[:1]), 1.0 - alphas[:-1]]), axis=0)
    return np.sum(colors * alphas * T, axis=0), 1.0 - T[-1] * (1.0 - alphas[-1])


#: Default position of the unit sample inside its unit step (fraction of the step): 1/2 puts
#: the unit samples of axis-aligned rays on voxel centres.
DEFAULT_SAMPLE_OFFSET = 0.5


def march(
    opacity_at,
    t_enter: np.ndarray,
    t_exit: np.ndarray,
    *,
    unit_step: float,
    correction: str = "none",
    oversampling: int = 1,
    sample_offset: float | np.ndarray | None = None,
    termination_threshold: float = 1.0,
    on_voxel=None,
    color_at=None,
    jittered: bool = False,
    segment=None,
    t_cut: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The integrator's sampling and compositing along rays, for any opacity field.

    ``opacity_at(t)`` returns the opacities (= gray colours) in [0, 1] at ray parameters
    ``t[N, rays]``. The clipped ray ``[t_enter, t_exit]`` holds ``round(length / unit_step)``
    unit steps; unit sample ``k`` sits at ``t_enter + (k + sample_offset) unit_step`` and its
    ``N`` samples at ``+ j unit_step / N``. Rays stop after a unit step once the accumulated
    opacity reaches ``termination_threshold`` (1 = never). ``on_voxel(alphas, visited)``,
    if given, sees every unit step's samples ``[N, rays]`` and the mask of rays that composite
    it (for statistics over the visited voxels). ``color_at(t)``, if given, returns the
    colours ``[N, rays, channels]`` at the samples (default: the gray ``C = a``); the
    intensity then has shape ``[rays, channels]``. ``jittered`` counts unit samples as the
    integrator does with jittered starts (every ``k`` with ``(k + offset) unit_step`` inside
    the box). ``t_cut`` (per ray, inf for none): a surface; samples (pre-integrated segments:
    their backs) at ``t >= t_cut`` add nothing, the others keep the corrections of their
    whole voxel, and the march stops after the last voxel with a sample in front of it.
    Returns ``(I, opacity)``.
    """
    preintegrated = correction == "preintegrated"
    t_enter, n_voxels, offsets = sample_grid(t_enter, t_exit, unit_step, oversampling,
                                             sample_offset, jittered and not preintegrated,
                                             preintegrated, t_cut)
    intensity = np.zeros(t_enter.shape + (1,))  # channels broadcast in at the first sample
    transmittance = np.ones(t_enter.shape)
    alive = n_voxels > 0
    k = 0
    if preintegrated:  # the front value of the first segment: one sub-step before sample 0
        s_front = opacity_at(t_enter[None] + offsets[:1] - unit_step / oversampling)[0]
    while np.any(alive):
        t = t_enter[None] + k * unit_step + offsets
        alphas = opacity_at(t)
        colors = alphas[..., None] if color_at is None else color_at(t)
        if on_voxel is not None:
            on_voxel(alphas, alive)
        if preintegrated:
            weights, emissions, s_front = segments_of(alphas, s_front, 1.0 / oversampling,
                                                      segment or preintegration.segment)
        else:
            weights = list(correct(correction, alphas))
            emissions = [None] * oversampling
        if t_cut is not None:  # the surface: what lies at or behind it is dropped
            weights, emissions = cut(t < t_cut[None], weights, emissions)
        intensity, transmittance = composite_voxel(intensity, transmittance, alive, colors,
                                                   weights, emissions, color_at is None)
        k += 1
        alive &= (k < n_voxels) & (1.0 - transmittance < termination_threshold)
    if color_at is None and intensity.shape[-1] == 1:
        intensity = intensity[..., 0]
    return intensity, 1.0 - transmittance


def sample_grid(t_enter, t_exit, unit_step: float, oversampling: int, sample_offset,
                jittered: bool, preintegrated: bool, t_cut) -> tuple:
    """``(t_enter, n_voxels, offsets[N, rays])``: the clipped rays' entries (missed rays at
    0, so their samples stay finite), their unit steps (in front of ``t_cut`` if given) and
    the samples' places in a step. ``sample_offset`` may be one value or one per ray
    (jittered starts); pre-integrated segments run between consecutive samples of the same
    grid (the unit sample is the front of the voxel's first segment), the backs are sampled."""
    t_enter = np.maximum(t_enter, 0.0)
    n_voxels = unit_step_count(t_enter, t_exit, unit_step, sample_offset, jittered)
    t_enter = np.where(n_voxels > 0, t_enter, 0.0)
    if sample_offset is None:
        sample_offset = DEFAULT_SAMPLE_OFFSET
    first = sample_offset + (1.0 / oversampling if preintegrated else 0.0)
    if t_cut is not None:  # the voxels with a sample in front of the surface
        n_voxels = steps_before(t_cut, t_enter, unit_step, first, n_voxels)
    offsets = (first + np.arange(oversampling)[:, None] / oversampling) * unit_step
    return t_enter, n_voxels, np.broadcast_to(offsets, (oversampling,) + t_enter.shape)


def composite_voxel(intensity, transmittance, alive, colors, weights, emissions,
                    gray: bool) -> tuple[np.ndarray, np.ndarray]:
    """One voxel's samples composited front to back behind ``transmittance`` (rays not
    ``alive`` unchanged); a gray march takes a pre-integrated segment's exact emission."""
    for c, a_c, emission in zip(colors, weights, emissions, strict=True):
        if emission is not None and gray:
            e = emission if np.ndim(emission) == 2 else emission[:, None]
            contribution = np.where(alive[:, None], transmittance[:, None] * e, 0.0)
        else:
            contribution = np.where(alive, transmittance * a_c, 0.0)[:, None] * c
        intensity = intensity + contribution
        transmittance = np.where(alive, transmittance * (1.0 - a_c), transmittance)
    return intensity, transmittance


def steps_before(t_cut, t_enter, unit_step: float, first, n_voxels) -> np.ndarray:
    """Unit steps with their first sample (at ``first`` unit steps in) before ``t_cut``."""
    with np.errstate(invalid="ignore"):
        ahead = (t_cut - t_enter) / unit_step - first
    return np.where(ahead > 0, np.minimum(np.ceil(np.where(ahead > 0, ahead, 0)), n_voxels),
                    0).astype(np.int64)


def cut(front: np.ndarray, weights: list, emissions: list) -> tuple[list, list]:
    """The samples (segments: their backs) not ``front`` of the surface add nothing."""
    weights = [np.where(f, w, 0.0) for f, w in zip(front, weights, strict=True)]
    emissions = [e if e is None else np.where(f if np.ndim(e) == 1 else f[:, None], e, 0.0)
                 for f, e in zip(front, emissions, strict=True)]
    return weights, emissions


def unit_step_count(t_enter, t_exit, unit_step: float, sample_offset, jittered: bool
                    ) -> np.ndarray:
    """Unit steps of each clipped ray: ``round(length / unit_step)``, or with jittered starts
    every ``k`` whose unit sample ``(k + offset) unit_step`` lies inside the box."""
    if jittered:
        count = np.maximum(np.ceil((t_exit - t_enter) / unit_step - sample_offset), 0)
    else:
        count = np.floor((t_exit - t_enter) / unit_step + 0.5)
    return np.where(t_exit > t_enter, count, 0).astype(np.int64)


def segments_of(values, s_front, length: float, segment) -> tuple[list, list, np.ndarray]:
    """``(alphas, emissions, last back value)`` of one voxel's pre-integrated segments, each
    from the previous sample's value to the next one's."""
    alphas, emissions = [], []
    for s_back in values:
        alpha, emission = segment(s_front, s_back, length)
        alphas.append(alpha)
        emissions.append(emission)
        s_front = s_back
    return alphas, emissions, s_front


def render_rays(
    grid: Grid,
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    max_value: float,
    shading: Shading | None = None,
    opacity_points=None,
    color_points=None,
    **march_options,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray casting of ``grid`` along world-space rays (the float64 twin of the integrator):
    ``a = clip(D / max_value, 0, 1)`` with trilinear ``D``, colour ``C = a`` (gray) or, with
    ``shading``, the Blinn–Phong colour of :func:`blinn_phong`; sampled and composited by
    :func:`march` (``unit_step``, ``correction``, ``oversampling``, ``sample_offset``,
    ``termination_threshold``). ``opacity_points``/``color_points``: a piecewise-linear
    transfer function (:func:`mi_opacorr.twin.transfer.classify`; with shading the colour is
    the Blinn–Phong base colour). Returns ``(intensity, opacity)``; intensity is ``[rays, 3]``
    with shading or colour points.
    """
    origins = np.asarray(origins, np.float64)
    directions = np.asarray(directions, np.float64)
    directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    M = np.asarray(grid.to_local, np.float64)
    o = origins @ M[:3, :3].T + M[:3, 3]
    d = directions @ M[:3, :3].T
    t0, t1 = unit_box_interval(o, d)

    def classified(t):
        p = o[None] + t[..., None] * d[None]
        return classify(grid.trilinear(p), max_value, opacity_points, color_points)

    def opacity_local(p):
        return classify(grid.trilinear(p), max_value, opacity_points, color_points)[0]

    shaded_at = None if shading is None else shaded_colours(
        grid, o, d, origins, directions, shading, max_value, march_options["unit_step"],
        classified, color_points, opacity_local)
    if march_options.get("correction") == "preintegrated" and (
            opacity_points is not None or color_points is not None):
        # segments between data values, integrated exactly through the TF
        tf_segment = segment_through(max_value, opacity_points, color_points)

        def data_at(t):
            return grid.trilinear(o[None] + t[..., None] * d[None])

        return march(data_at, t0, t1, segment=tf_segment,
                     color_at=None if shading is None else shaded_at, **march_options)

    def opacity_at(t):
        return classified(t)[0]

    if shading is None:
        if color_points is None and opacity_points is None:
            return march(opacity_at, t0, t1, **march_options)
        color = (lambda t: classified(t)[1]) if color_points is not None else (
            lambda t: classified(t)[1][..., None])
        intensity, opacity = march(opacity_at, t0, t1, color_at=color, **march_options)
        return (intensity if color_points is not None else intensity[..., 0]), opacity

    return march(opacity_at, t0, t1, color_at=shaded_at, **march_options)


def shaded_colours(grid: Grid, o, d, origins, directions, shading: Shading, max_value: float,
                   unit_step: float, classified, color_points, opacity_local=None):
    """``color_at(t)`` of the shaded transfer function along the rays (grid coordinates
    ``o + t d``; the TF's colour, if any, times the base colour; ``opacity_local(p)``: the
    opacity at local points, for the self-shadow march)."""

    def color_at(t):
        p = o[None] + t[..., None] * d[None]
        if shading.gradient == "grid":
            index_gradient = index_gradient_grid(grid, p)
        else:
            index_gradient = index_gradient_sample(grid, p, shading.gradient_step)
        # zero test on the normalized data's change per unit step, as the integrator does
        min_length = shading.zero_gradient * max_value / unit_step
        normal = outward_normal(world_gradient(grid, index_gradient), min_length)
        points = origins + t[..., None] * directions
        lights = lights_at(points, shading)
        if shading.shadow_step is not None:
            lights = shadowed_lights(grid, points, lights, shading, unit_step, opacity_local)
        per_sample = shading
        if color_points is not None:  # the transfer function's colour times the base colour
            base = classified(t)[1] * np.asarray(shading.base_color, np.float64)
            per_sample = replace(shading, base_color=base)
        return blinn_phong(normal, -directions[None], lights, per_sample)

    return color_at


#: The self-shadow march stops once its transmittance is at or below this
#: (mi_opacorr.march.SHADOW_MIN_TRANSMITTANCE).
SHADOW_MIN_TRANSMITTANCE = 1e-4


def shadowed_lights(grid: Grid, points, lights: list, shading: Shading, unit_step: float,
                    opacity_local) -> list:
    """``lights`` (directional, then point lights) with each irradiance times the volume's
    transmittance from world ``points`` toward it: steps of ``shading.shadow_step`` unit
    steps, the first half a step out, each sample's opacity under Lacroute's correction to
    the step's length, stopped after the step where T first falls to 1e-4."""
    M = np.asarray(grid.to_local, np.float64)
    out = []
    for index, (w, E) in enumerate(lights):
        w = np.broadcast_to(w, np.shape(points))
        if index < len(shading.lights):
            dist = np.full(np.shape(points)[:-1], np.inf)
        else:
            position = np.asarray(shading.point_lights[index - len(shading.lights)][0])
            dist = np.linalg.norm(position - points, axis=-1)
        T = transmittance_toward(points @ M[:3, :3].T + M[:3, 3], w @ M[:3, :3].T, dist,
                                 unit_step * shading.shadow_step, shading.shadow_step,
                                 opacity_local)
        out.append((w, E * T[..., None]))
    return out


def transmittance_toward(o, d, dist, step: float, power: float, opacity_local) -> np.ndarray:
    """Transmittance along local rays ``o + t d`` (``t`` in world units) up to ``dist``."""
    shape = np.shape(o)[:-1]
    o, d, dist = o.reshape(-1, 3), d.reshape(-1, 3), dist.reshape(-1)
    t0, t1 = unit_box_interval(o, d)
    t_enter, t_exit = np.maximum(t0, 0.0), np.minimum(t1, dist)
    n = np.where(t_exit > t_enter, np.floor((t_exit - t_enter) / step + 0.5), 0.0)
    T = np.ones(len(o))
    alive = np.ones(len(o), bool)
    for k in range(int(n.max()) if len(n) else 0):
        live = alive & (k < n)
        t = t_enter + (k + 0.5) * step
        p = o + np.where(live, t, 0.0)[:, None] * d
        a = np.clip(opacity_local(p), 0.0, 1.0)
        T = np.where(live, T * (1.0 - a) ** power, T)
        alive = live & (T > SHADOW_MIN_TRANSMITTANCE)
    return T.reshape(shape)


#: Steps of the twin's brute-force integration of one segment through a transfer function.
SEGMENT_STEPS = 2000


def segment_through(max_value: float, opacity_points, color_points):
    """``segment(D_f, D_b, length) -> (alpha, emission)`` of segments whose data value varies
    linearly from ``D_f`` to ``D_b``, integrated through the TF by :data:`SEGMENT_STEPS`
    exact steps of constant opacity and colour (emission ``[rays, 3]`` with colour points)."""

    def segment(front, back, length):
        u = (np.arange(SEGMENT_STEPS) + 0.5) / SEGMENT_STEPS
        values = front[:, None] + (back - front)[:, None] * u[None]
        a, colour = classify(values, max_value, opacity_points, color_points)
        step_depth = -np.log1p(-np.clip(a, 0.0, 1.0 - 1e-12)) * length / SEGMENT_STEPS
        depth = np.cumsum(step_depth, axis=1)
        weight = np.exp(-(depth - step_depth)) * -np.expm1(-step_depth)
        alpha = -np.expm1(-depth[:, -1])
        if np.ndim(colour) == 3:
            return alpha, np.sum(colour * weight[..., None], axis=1)
        return alpha, np.sum(colour * weight, axis=1)

    return segment
