r"""Float64 numpy twin of the integrator: corrections, transfer function and ray caster.

This module imports neither drjit nor mitsuba, so tests can compare the integrator against an
independent implementation of the same algorithm. Array conventions: opacity stacks have the
``N`` samples of a voxel on axis 0 (``alphas[0]`` is the unit sample), grids are ``[z, y, x]``.

Formulas (Lee & Newman; Lacroute):

* compositing, front to back: :math:`I = \sum_i C_i a_i \prod_{j<i} (1 - a_j)`;
* ``lacroute``: :math:`a' = 1 - (1 - a)^{1/N}`;
* ``newman``: :math:`a_i' = p a_i` with ``p`` the root in [0, 1] of the quadratic through
  ``p = 0, 1/2, 1`` of :math:`F(p) = \prod_i (1 - p a_i) - (1 - a_1)`;
* ``exact``: the same with the exact root of ``F`` (here by bisection);
* ``geometric``: one ``p`` per voxel, but for the voxel transparency
  :math:`(\prod_i (1 - a_i))^{1/N}` (Lacroute's), see :func:`correct_geometric`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import preintegration

HALF = 0.5


# --------------------------------------------------------------------------- corrections


def correct_none(alphas: np.ndarray) -> np.ndarray:
    """No correction."""
    return np.asarray(alphas, np.float64)


def correct_lacroute(alphas: np.ndarray) -> np.ndarray:
    r""":math:`a' = 1 - (1 - a)^{1/N}`, evaluated as ``-expm1(log1p(-a) / N)``."""
    alphas = np.asarray(alphas, np.float64)
    with np.errstate(divide="ignore"):
        return -np.expm1(np.log1p(-alphas) / alphas.shape[0])


def newman_residual(alphas: np.ndarray, p: float | np.ndarray) -> np.ndarray:
    r""":math:`F(p) = \prod_i (1 - p a_i) - (1 - a_1)` (direct form; float64 is enough here)."""
    alphas = np.asarray(alphas, np.float64)
    return np.prod(1.0 - p * alphas, axis=0) - (1.0 - alphas[0])


def quadratic_fit(F0, Fh, F1):
    """Coefficients of the quadratic through ``(0, F0), (1/2, Fh), (1, F1)``."""
    vandermonde = np.array([[1.0, 0.0, 0.0], [1.0, HALF, HALF**2], [1.0, 1.0, 1.0]])
    coeffs = np.linalg.solve(vandermonde, np.stack([F0, Fh, F1]).reshape(3, -1))
    return coeffs.reshape((3,) + np.shape(F0))


def quadratic_root_unit(c0, c1, c2) -> np.ndarray:
    """Root in [0, 1] of ``c0 + c1 p + c2 p^2`` given ``c0 > 0 > c0 + c1 + c2``.

    Independent of the Dr.Jit version's case analysis: both real roots from the textbook
    formula (the linear root where ``c2 = 0``), keeping the one nearest to [0, 1], clamped.
    Float64 makes the textbook formula's cancellation harmless at the tested tolerances.
    """
    c0, c1, c2 = (np.atleast_1d(np.asarray(c, np.float64)) for c in (c0, c1, c2))
    with np.errstate(divide="ignore", invalid="ignore"):
        sq = np.sqrt(np.maximum(c1 * c1 - 4.0 * c2 * c0, 0.0))  # a near-double root: vertex
        quadratic = np.stack([(-c1 - sq) / (2.0 * c2), (-c1 + sq) / (2.0 * c2)])
        linear = -c0 / c1
    roots = np.where(np.abs(c2) > 1e-300, quadratic, linear[None])
    roots = np.where(np.isfinite(roots), roots, np.inf)
    distance = np.abs(np.clip(roots, 0.0, 1.0) - roots)
    best = np.take_along_axis(roots, np.argmin(distance, axis=0)[None], axis=0)[0]
    return np.clip(best, 0.0, 1.0)


def newman_scale(alphas: np.ndarray) -> np.ndarray:
    """The paper's quadratic-fit ``p``, with the degenerate cases of the Dr.Jit version:
    ``p = 0`` when ``a_1 = 0`` (all-zero voxel included), ``p = 1`` when ``F(1) >= 0``."""
    alphas = np.asarray(alphas, np.float64)
    F0 = alphas[0]
    Fh = newman_residual(alphas, HALF)
    F1 = newman_residual(alphas, 1.0)
    p = np.ones(np.shape(F0))
    solve = (F0 > 0.0) & (F1 < 0.0)
    if np.any(solve):
        c0, c1, c2 = quadratic_fit(F0[solve], Fh[solve], F1[solve])
        p[solve] = quadratic_root_unit(c0, c1, c2)
    p[F0 <= 0.0] = 0.0
    return p


def newman_scale_exact(alphas: np.ndarray) -> np.ndarray:
    """The exact root of ``F`` on [0, 1] by bisection (F is decreasing in p), with the
    degenerate cases of :func:`newman_scale` (``a_1 = 0``: 0, else ``F(1) >= 0``: 1)."""
    alphas = np.asarray(alphas, np.float64)
    lo = np.zeros(alphas.shape[1:])
    hi = np.ones(alphas.shape[1:])
    for _ in range(60):  # 2^-60 < float64 resolution on [0, 1]
        mid = 0.5 * (lo + hi)
        positive = newman_residual(alphas, mid) > 0.0
        lo = np.where(positive, mid, lo)
        hi = np.where(positive, hi, mid)
    p = np.where(newman_residual(alphas, 1.0) >= 0.0, 1.0, 0.5 * (lo + hi))
    return np.where(alphas[0] <= 0.0, 0.0, p)  # a_1 = 0 first, as in newman_scale


def correct_newman(alphas: np.ndarray) -> np.ndarray:
    """All N samples of a voxel scaled by the same quadratic-fit ``p``."""
    alphas = np.asarray(alphas, np.float64)
    return newman_scale(alphas)[None] * alphas


def correct_exact(alphas: np.ndarray) -> np.ndarray:
    """All N samples of a voxel scaled by the exact root of F (bisection)."""
    alphas = np.asarray(alphas, np.float64)
    return newman_scale_exact(alphas)[None] * alphas


#: Newton steps of the geometric mode; equals corrections.GEOMETRIC_ITERATIONS (tested).
GEOMETRIC_ITERATIONS = 1


def correct_geometric(alphas: np.ndarray, iterations: int = GEOMETRIC_ITERATIONS) -> np.ndarray:
    """The geometric mode, same algorithm as the Dr.Jit version in float64: target
    ``T_v = (prod (1 - a_i))^(1/N)``; ``p`` from the tangent start of ``P^(1/N) - T_v^(1/N)``
    and ``iterations`` Newton steps on ``P - T_v``; samples scaled by ``p``; the last sample's
    opacity set so the voxel transparency is exactly ``T_v``."""
    a = np.asarray(alphas, np.float64)
    n = a.shape[0]
    if n == 1:
        return a.copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        log_P1 = np.sum(np.log1p(-a), axis=0)
        target = np.exp(log_P1 / n)
        S = a.sum(axis=0)
        p = np.clip(n * (1.0 - np.exp(log_P1 / n**2)) / np.where(S > 0, S, 1.0), 0.0, 1.0)
        for _ in range(iterations):
            P = np.prod(1.0 - p * a, axis=0)
            dP = -np.sum(a * P / (1.0 - p * a), axis=0)
            dP = np.where(np.isfinite(dP) & (dP < 0), dP, -1.0)
            p = np.clip(p - (P - target) / dP, 0.0, 1.0)
        opaque = a.max(axis=0) >= 1.0
        p = np.where(S <= 0, 0.0, np.where(opaque, 1.0, p))
        out = p[None] * a
        Q = np.prod(1.0 - out[:-1], axis=0)
        last = np.clip(1.0 - target / np.where(Q > 0, Q, 1.0), 0.0, 1.0)
        out[-1] = np.where(opaque | (Q <= 0), out[-1], last)
    return out


CORRECTION_FUNCTIONS = {
    "none": correct_none,
    "lacroute": correct_lacroute,
    "newman": correct_newman,
    "exact": correct_exact,
    "geometric": correct_geometric,
}


def correct(mode: str, alphas: np.ndarray) -> np.ndarray:
    """Apply correction ``mode`` to a stack of voxel samples (``N`` on axis 0)."""
    if np.shape(alphas)[0] == 1:
        return np.asarray(alphas, np.float64)  # N = 1: every mode is the unit render
    return CORRECTION_FUNCTIONS[mode](alphas)


def composite(colors: np.ndarray, alphas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Front-to-back compositing along axis 0: returns ``(I, accumulated opacity)``."""
    T = np.cumprod(np.concatenate([np.ones_like(alphas[:1]), 1.0 - alphas[:-1]]), axis=0)
    return np.sum(colors * alphas * T, axis=0), 1.0 - T[-1] * (1.0 - alphas[-1])


# --------------------------------------------------------------------------- ray caster


@dataclass
class Grid:
    """A scalar grid ``data[z, y, x]``, cell-centred on the unit cube of its local frame
    (Mitsuba's gridvolume convention), placed in the world by the 4x4 matrix ``to_local``."""

    data: np.ndarray
    to_local: np.ndarray

    def trilinear(self, p_local: np.ndarray) -> np.ndarray:
        """Trilinear lookup at local points ``p_local[..., 3]`` (x, y, z), clamped at the
        outer voxel centres like Mitsuba's gridvolume."""
        data = np.asarray(self.data, np.float64)
        res = np.array(data.shape[::-1], np.float64)  # (nx, ny, nz)
        g = np.clip(p_local * res - 0.5, 0.0, res - 1.0)
        i0 = np.minimum(np.floor(g), np.maximum(res - 2.0, 0.0)).astype(np.int64)
        f = g - i0
        i1 = np.minimum(i0 + 1, (res - 1).astype(np.int64))
        out = 0.0
        for dz in (0, 1):
            wz = f[..., 2] if dz else 1.0 - f[..., 2]
            iz = i1[..., 2] if dz else i0[..., 2]
            for dy in (0, 1):
                wy = f[..., 1] if dy else 1.0 - f[..., 1]
                iy = i1[..., 1] if dy else i0[..., 1]
                for dx in (0, 1):
                    wx = f[..., 0] if dx else 1.0 - f[..., 0]
                    ix = i1[..., 0] if dx else i0[..., 0]
                    out = out + wz * wy * wx * data[iz, iy, ix]
        return out


def unit_box_interval(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test against ``[0, 1]^3``: entry and exit parameters (``t0 > t1`` on a miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta = (0.0 - o) * inv
        tb = (1.0 - o) * inv
    lo = np.where(np.isnan(ta), -np.inf, np.minimum(ta, tb))
    hi = np.where(np.isnan(tb), np.inf, np.maximum(ta, tb))
    return lo.max(axis=-1), hi.min(axis=-1)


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
    the box). Returns ``(I, opacity)``.
    """
    t_enter = np.maximum(t_enter, 0.0)
    n_voxels = np.where(t_exit > t_enter, np.floor((t_exit - t_enter) / unit_step + 0.5), 0)
    if jittered and correction != "preintegrated":  # every unit sample inside the box
        n_voxels = np.where(t_exit > t_enter, np.maximum(
            np.ceil((t_exit - t_enter) / unit_step - sample_offset), 0), 0)
    n_voxels = n_voxels.astype(np.int64)
    t_enter = np.where(n_voxels > 0, t_enter, 0.0)  # missed rays: keep their samples finite
    intensity = np.zeros(t_enter.shape + (1,))  # channels broadcast in at the first sample
    transmittance = np.ones(t_enter.shape)
    alive = n_voxels > 0
    k = 0
    # sample_offset may be one value or one per ray (jittered starts). preintegrated: the
    # offset of the segment grid (default 0: the segments tile the ray from its entry), the
    # samples are the segments' back ends.
    preintegrated = correction == "preintegrated"
    if sample_offset is None:
        sample_offset = 0.0 if preintegrated else DEFAULT_SAMPLE_OFFSET
    first = sample_offset + (1.0 / oversampling if preintegrated else 0.0)
    offsets = (first + np.arange(oversampling)[:, None] / oversampling) * unit_step
    offsets = np.broadcast_to(offsets, (oversampling,) + t_enter.shape)
    if preintegrated:  # the front value of the first segment: one sub-step before sample 0
        s_front = opacity_at(t_enter[None] + offsets[:1] - unit_step / oversampling)[0]
    while np.any(alive):
        t = t_enter[None] + k * unit_step + offsets
        alphas = opacity_at(t)
        colors = alphas[..., None] if color_at is None else color_at(t)
        if on_voxel is not None:
            on_voxel(alphas, alive)
        if preintegrated:
            segments = []
            for s_back in alphas:
                segments.append(preintegration.segment(s_front, s_back, 1.0 / oversampling))
                s_front = s_back
            weights = [alpha for alpha, _ in segments]
            emissions = [emission for _, emission in segments]
        else:
            weights = list(correct(correction, alphas))
            emissions = [None] * oversampling
        for c, a_c, emission in zip(colors, weights, emissions, strict=True):
            if emission is not None and color_at is None:  # gray: the exact segment emission
                contribution = np.where(alive, transmittance * emission, 0.0)[:, None]
            else:
                contribution = np.where(alive, transmittance * a_c, 0.0)[:, None] * c
            intensity = intensity + contribution
            transmittance = np.where(alive, transmittance * (1.0 - a_c), transmittance)
        k += 1
        alive &= (k < n_voxels) & (1.0 - transmittance < termination_threshold)
    if color_at is None:
        intensity = intensity[..., 0]
    return intensity, 1.0 - transmittance


# --------------------------------------------------------------------------- shading


def index_gradient_grid(grid: Grid, p_local: np.ndarray) -> np.ndarray:
    """Scheme 1: the central differences of the grid points (one-sided at the border, 0 along
    an axis of one voxel), trilinearly interpolated at ``p_local``; data units per voxel."""
    data = np.asarray(grid.data, np.float64)
    components = []
    for axis in (2, 1, 0):  # x, y, z
        if data.shape[axis] == 1:
            components.append(np.zeros(p_local.shape[:-1]))
            continue
        forward = np.diff(data, axis=axis)  # D[i+1] - D[i]
        pad_lo = [(0, 0)] * 3
        pad_hi = [(0, 0)] * 3
        pad_lo[axis] = (1, 0)
        pad_hi[axis] = (0, 1)
        # central (f[i+1] - f[i-1]) / 2 inside; the lone forward/backward difference at the ends
        left = np.pad(forward, pad_lo, mode="edge")
        right = np.pad(forward, pad_hi, mode="edge")
        components.append(Grid((left + right) / 2.0, grid.to_local).trilinear(p_local))
    return np.stack(components, axis=-1)


def index_gradient_sample(grid: Grid, p_local: np.ndarray, step: float) -> np.ndarray:
    """Scheme 2: central differences of the interpolated field at ``p_local`` with a step of
    ``step`` voxels, the displaced points clamped to the outer voxel centres (divided by the
    distance actually spanned; 0 where it is 0). Data units per voxel."""
    res = np.array(np.shape(grid.data)[::-1], np.float64)
    g = np.clip(p_local * res - 0.5, 0.0, res - 1.0)
    out = []
    for axis in range(3):
        hi, lo = g.copy(), g.copy()
        hi[..., axis] = np.minimum(g[..., axis] + step, res[axis] - 1.0)
        lo[..., axis] = np.maximum(g[..., axis] - step, 0.0)
        span = hi[..., axis] - lo[..., axis]
        diff = grid.trilinear((hi + 0.5) / res) - grid.trilinear((lo + 0.5) / res)
        out.append(np.where(span > 0.0, diff / np.where(span > 0.0, span, 1.0), 0.0))
    return np.stack(out, axis=-1)


def world_gradient(grid: Grid, index_gradient: np.ndarray) -> np.ndarray:
    """Index-space gradient -> world space: ``J^T grad`` with ``J = d(index) / d(world)``
    (handles anisotropic and rotated voxels)."""
    res = np.array(np.shape(grid.data)[::-1], np.float64)
    jacobian = np.diag(res) @ np.asarray(grid.to_local, np.float64)[:3, :3]
    return index_gradient @ jacobian


def outward_normal(gradient: np.ndarray, min_length: float) -> np.ndarray:
    """``-g / |g|``, the zero vector where ``|g| <= min_length``."""
    length = np.linalg.norm(gradient, axis=-1, keepdims=True)
    ok = length > min_length
    return np.where(ok, -gradient / np.where(ok, length, 1.0), 0.0)


@dataclass
class Shading:
    """Parameters of the shaded transfer function (see :mod:`mi_opacorr.shading`).
    ``lights`` holds ``(direction the light travels, irradiance RGB)`` of directional lights
    (Mitsuba's ``directional`` emitter), ``point_lights`` ``(position, intensity RGB)``."""

    lights: list
    point_lights: list = ()
    gradient: str = "grid"
    gradient_step: float = 1.0
    ambient: float = 0.1
    diffuse: float = 0.7
    specular: float = 0.2
    shininess: float = 20.0
    base_color: tuple = (1.0, 1.0, 1.0)
    two_sided: bool = True
    zero_gradient: float = 1e-6


def lights_at(points: np.ndarray, shading: Shading) -> list:
    """``(unit direction towards the light, irradiance)`` of every light at world points."""
    out = []
    for travel, irradiance in shading.lights:
        w = -np.asarray(travel, np.float64)
        out.append((w / np.linalg.norm(w), np.asarray(irradiance, np.float64)))
    for position, intensity in shading.point_lights:
        to_light = np.asarray(position, np.float64) - points
        dist_sq = np.sum(to_light**2, axis=-1, keepdims=True)
        out.append((to_light / np.sqrt(dist_sq), np.asarray(intensity, np.float64) / dist_sq))
    return out


def blinn_phong(normal: np.ndarray, view: np.ndarray, lights: list,
                shading: Shading) -> np.ndarray:
    """Sample colours ``[..., 3]`` for unit normals (or zero), unit view vectors and the
    ``lights`` of :func:`lights_at`."""
    base = np.asarray(shading.base_color, np.float64)
    diffuse_sum = np.zeros(np.shape(normal)[:-1] + (3,))
    specular_sum = np.zeros(np.shape(normal)[:-1] + (3,))
    for w, E in lights:
        h = w + view
        h = h / np.linalg.norm(h, axis=-1, keepdims=True)
        n_dot_l = np.sum(normal * w, axis=-1)
        n_dot_h = np.sum(normal * h, axis=-1)
        if shading.two_sided:
            lit_l, lit_h = np.abs(n_dot_l), np.abs(n_dot_h)
        else:
            lit_l = np.maximum(n_dot_l, 0.0)
            lit_h = np.where(n_dot_l > 0.0, np.maximum(n_dot_h, 0.0), 0.0)
        diffuse_sum = diffuse_sum + lit_l[..., None] * E
        specular_sum = specular_sum + (lit_h ** shading.shininess)[..., None] * E
    return base * (shading.ambient + shading.diffuse * diffuse_sum) + \
        shading.specular * specular_sum


def render_rays(
    grid: Grid,
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    max_value: float,
    shading: Shading | None = None,
    **march_options,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray casting of ``grid`` along world-space rays (the float64 twin of the integrator):
    ``a = clip(D / max_value, 0, 1)`` with trilinear ``D``, colour ``C = a`` (gray) or, with
    ``shading``, the Blinn–Phong colour of :func:`blinn_phong`; sampled and composited by
    :func:`march` (``unit_step``, ``correction``, ``oversampling``, ``sample_offset``,
    ``termination_threshold``). Returns ``(intensity, opacity)``; intensity is ``[rays, 3]``
    with shading.
    """
    origins = np.asarray(origins, np.float64)
    directions = np.asarray(directions, np.float64)
    directions = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    M = np.asarray(grid.to_local, np.float64)
    o = origins @ M[:3, :3].T + M[:3, 3]
    d = directions @ M[:3, :3].T
    t0, t1 = unit_box_interval(o, d)

    def opacity_at(t):
        p = o[None] + t[..., None] * d[None]
        return np.clip(grid.trilinear(p) / max_value, 0.0, 1.0)

    if shading is None:
        return march(opacity_at, t0, t1, **march_options)

    def color_at(t):
        p = o[None] + t[..., None] * d[None]
        if shading.gradient == "grid":
            index_gradient = index_gradient_grid(grid, p)
        else:
            index_gradient = index_gradient_sample(grid, p, shading.gradient_step)
        # zero test on the normalized data's change per unit step, as the integrator does
        min_length = shading.zero_gradient * max_value / march_options["unit_step"]
        normal = outward_normal(world_gradient(grid, index_gradient), min_length)
        return blinn_phong(normal, -directions[None], lights_at(origins + t[..., None] *
                                                                directions, shading), shading)

    return march(opacity_at, t0, t1, color_at=color_at, **march_options)
