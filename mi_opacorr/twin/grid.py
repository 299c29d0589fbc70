"""Float64 twin of :mod:`mi_opacorr.grid`: trilinear lookups, box clipping and both
gradient schemes on a ``[z, y, x]`` grid cell-centred on its local unit cube."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
