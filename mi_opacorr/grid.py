"""The volume as the ray caster sees it: storage, gathers, trilinear interpolation, gradients,
box clipping and the world-to-grid map.

Grid coordinates put voxel ``(i, j, k)``'s centre at the integer point ``(i, j, k)``:
``g = local * resolution - 1/2`` with ``local`` the gridvolume's unit cube (Mitsuba's
cell-centred convention); lookups clamp at the outer voxel centres. Ray parameters stay in
world units. Works in every variant (``scalar_*`` included, on plain Python floats). The
float64 twin is :mod:`mi_opacorr.twin.grid`.
"""

from __future__ import annotations

import functools
import re
import warnings

import drjit as dr
import mitsuba as mi
import numpy as np

from . import corner_cache, ray_axes
from .lookup import CORNERS, decode_difference
from .storage import (  # noqa: F401 (MACRO_APRON re-exported)
    MACRO_APRON,
    MACRO_CELL,
    Words,
    lane_value,
    macro_ranges,
    row_values,
    unbrick,
    word_index,
)

#: Relative tolerance when checking the transform parsed from the volume against its bbox
#: (Mitsuba prints matrices with 6 significant digits).
TRANSFORM_CHECK_RTOL = 1e-4

INF = float("inf")

_MATRIX_RE = re.compile(r"to_local\s*=\s*Transform\[\s*matrix=(\[\[.*?\]\])", re.DOTALL)


# --------------------------------------------------------------------------- placement


def volume_to_local(volume) -> np.ndarray:
    """The 4x4 world-to-local matrix of a gridvolume (local = its unit cube), float64.

    Mitsuba 3.9 does not expose ``to_world`` through ``traverse`` (no public API for it); its
    ``to_string`` prints the matrix with 6 significant digits. Axis-aligned volumes (the
    common case: scale and translate, possibly mirrored) are rebuilt exactly from the float32
    bounding box; others use the printed matrix. Either way the result is checked against
    ``bbox()``.
    """
    bbox = volume.bbox()
    lo = np.array([float(bbox.min[i]) for i in range(3)])
    hi = np.array([float(bbox.max[i]) for i in range(3)])
    flat = [axis for axis, size in zip("xyz", hi - lo, strict=True) if not size > 0.0]
    if flat:
        raise ValueError(
            f"opacorr: parameter 'volume': its to_world maps the grid to a box of zero size "
            f"along {', '.join(flat)} (a zero scale); give every axis a positive extent")
    match = _MATRIX_RE.search(str(volume))
    if match is None:
        warnings.warn("opacorr: could not read the volume's to_world; assuming it is "
                      "axis-aligned (scale + translate)", stacklevel=3)
        printed = np.eye(4)
    else:
        rows = re.findall(r"\[([^\[\]]+)\]", match.group(1))
        printed = np.array([[float(v) for v in r.split(",")] for r in rows])
    linear = printed[:3, :3]
    if np.count_nonzero(linear - np.diag(np.diag(linear))) == 0:
        extent = hi - lo
        sign = np.sign(np.diag(linear))
        to_local = np.eye(4)
        to_local[:3, :3] = np.diag(sign / extent)
        to_local[:3, 3] = np.where(sign > 0, -lo, hi) / extent
    else:
        to_local = printed
    corners = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    world = corners @ np.linalg.inv(to_local).T
    scale = max(np.abs(hi - lo).max(), 1e-30)
    if not (np.allclose(world[:, :3].min(0), lo, atol=TRANSFORM_CHECK_RTOL * scale)
            and np.allclose(world[:, :3].max(0), hi, atol=TRANSFORM_CHECK_RTOL * scale)):
        raise ValueError(
            "opacorr: parameter 'volume': its to_world is inconsistent (Mitsuba's to_local does "
            "not invert it, so its bounding box and lookups disagree); a rotate() with a "
            "non-unit axis does this: normalize the axis"
        )
    return to_local


def compact_to_local(to_world: np.ndarray) -> np.ndarray:
    """The world-to-local matrix of an exact ``to_world`` (an ``opacorr_grid``'s)."""
    linear = np.asarray(to_world, np.float64)[:3, :3]
    flat = [axis for axis, column in zip("xyz", linear.T, strict=True)
            if not np.linalg.norm(column) > 0.0]
    if flat or not abs(np.linalg.det(linear)) > 0.0:
        raise ValueError(
            "opacorr: parameter 'volume': its to_world maps the grid to a box of zero size"
            + (f" along {', '.join(flat)}" if flat else "") + "; give every axis a positive "
            "extent")
    return np.linalg.inv(to_world)


def voxel_spacing(to_local: np.ndarray, resolution) -> tuple[float, float, float]:
    """World-space length of one voxel along each grid axis."""
    to_world = np.linalg.inv(to_local)
    return tuple(float(np.linalg.norm(to_world[:3, i]) / n) for i, n in enumerate(resolution))


def central_differences(data: np.ndarray) -> np.ndarray:
    """Gradient of a grid ``data[z, y, x]`` at its points, in data units per voxel, as
    ``[z, y, x, (d/dx, d/dy, d/dz)]`` float64: central differences inside, one-sided at the
    border, 0 along an axis of one voxel (the paper's scheme 1 before interpolation)."""
    data = np.asarray(data, np.float64)
    out = np.zeros(data.shape + (3,))
    for component, axis in enumerate((2, 1, 0)):  # x, y, z are array axes 2, 1, 0
        if data.shape[axis] > 1:
            out[..., component] = np.gradient(data, axis=axis, edge_order=1)
    return out


def box_interval(o: mi.Point3f, d: mi.Vector3f, lo, hi) -> tuple[mi.Float, mi.Float]:
    """Slab test of rays against the box ``[lo, hi]`` (per axis, grid coordinates); rays
    parallel to a slab are handled explicitly (no ``0 * inf``). ``(t_enter, t_exit)``,
    empty if enter >= exit."""
    t_lo, t_hi = mi.Float(-INF), mi.Float(INF)
    for axis in range(3):
        low, high = (b if isinstance(b, mi.Float) else float(b) for b in (lo[axis], hi[axis]))
        oa, da = o[axis], d[axis]
        parallel = da == 0.0
        inv = 1.0 / dr.select(parallel, 1.0, da)
        ta, tb = (low - oa) * inv, (high - oa) * inv
        inside = (oa >= low) & (oa <= high)
        t_lo = dr.maximum(t_lo, dr.select(parallel, dr.select(inside, -INF, INF),
                                          dr.minimum(ta, tb)))
        t_hi = dr.minimum(t_hi, dr.select(parallel, dr.select(inside, INF, -INF),
                                          dr.maximum(ta, tb)))
    return t_lo, t_hi


# --------------------------------------------------------------------------- storage


def is_scalar_variant() -> bool:
    """``scalar_*`` variants trace per pixel on plain Python floats (no gathers)."""
    return mi.variant().startswith("scalar")


def device_array(rows: np.ndarray):
    """A ``[n, k]`` float table as a flat Dr.Jit array (numpy rows in scalar variants).

    Copied into memory Dr.Jit allocated itself: an array wrapping numpy's buffer may be
    flagged unaligned, and then k-float packet gathers fall back to k separate gathers."""
    rows = np.ascontiguousarray(rows, np.float32)
    if is_scalar_variant():
        return rows
    values = mi.Float(rows.ravel())
    owned = dr.zeros(mi.Float, dr.width(values))
    dr.scatter(owned, values, dr.arange(mi.UInt32, dr.width(values)))
    dr.eval(owned)
    return owned


def gather(data, index, width: int = 1):
    """``width`` consecutive floats of a flat table at row ``index`` (one packet gather)."""
    kind = {1: mi.Float, 2: mi.Array2f, 4: mi.Array4f}[width]
    if isinstance(index, int):  # scalar variants: a Python index into a host array
        row = data[index]
        return row if width == 1 else kind(*row)
    return dr.gather(kind, data, index)


def affine_row(row: np.ndarray, v: tuple, offset: float):
    """``row[:3] . v + offset``, skipping zero coefficients (axis-aligned volumes)."""
    out = offset
    for c, x in zip(row[:3], v, strict=True):
        if c != 0.0:
            out = dr.fma(float(c), x, out)
    return out


def _interpolate_corners(c: dict, fx, fy, fz):
    """Trilinear interpolation of per-corner values (the order of :meth:`Grid.trilinear`)."""
    def lerp_x(ey, ez):
        return dr.lerp(c[(0, ey, ez)], c[(1, ey, ez)], fx)
    c0 = dr.lerp(lerp_x(0, 0), lerp_x(1, 0), fy)
    c1 = dr.lerp(lerp_x(0, 1), lerp_x(1, 1), fy)
    return dr.lerp(c0, c1, fz)


def _face_corners(ex: int) -> list:
    """The corners ``(ex, ey, ez)`` of a cell's x face in a face word's order (``ey + 2 ez``)."""
    return [(ex, ey, ez) for ez in (0, 1) for ey in (0, 1)]


def _bilinear(c: list, fy, fz):
    """A face's 4 values (:func:`_face_corners` order) interpolated at ``(fy, fz)``."""
    return dr.lerp(dr.lerp(c[0], c[1], fy), dr.lerp(c[2], c[3], fy), fz)


def reader(data, width: int = 1):
    """``index -> value`` of a table: packed words fetch and unpack, float tables gather."""
    if isinstance(data, Words):
        return data.fetch
    return lambda index: gather(data, index, width)


#: Bytes a voxel of the ``grid`` scheme's float32 table: D and its three differences.
FLOAT_TABLE_BYTES = 16

#: The largest float table a packed grid's shaded lookups use: 128^3 (32 MiB) in a 48 MiB
#: L3 cache. Measured side by side at 128^3 before this choice (3 views, N = 1, 2, 5): the
#: packed words' stored differences ran at 0.78-1.09x the float table's speed there, and
#: out of cache (256^3 and up, bench_user_path.csv) at 1.0-1.5x along -z and oblique views.
IN_CACHE_TABLE_BYTES = 32 * 2**20


class Grid:
    """One single-channel grid (a ``gridvolume``, or an ``opacorr_grid`` holding packed
    words): where it sits and how it is read."""

    def __init__(self, volume, resolution: tuple[int, int, int]) -> None:
        self.volume = volume
        self.resolution = resolution  # (nx, ny, nz)
        self.voxels = int(np.prod(resolution))
        # an opacorr_grid carries its to_world exactly; a gridvolume's is read back
        self.compact = bool(getattr(volume, "is_opacorr_grid", False))
        self.to_local = (compact_to_local(volume.to_world) if self.compact
                         else volume_to_local(volume))
        self.scalar = is_scalar_variant()
        nx, ny, nz = resolution
        # Flat-index strides of the x, y, z axes, and the offsets of the +x, +y, +z cell
        # corners (0 along an axis of one voxel, where both corners coincide).
        self.axis_strides = (1, nx, nx * ny)
        self.corner_strides = (int(nx > 1), nx * int(ny > 1), nx * ny * int(nz > 1))
        # d(grid coordinates) / d(world) as an affine map: g = local * n - 1/2
        self.to_grid = np.diag(list(resolution) + [1.0]) @ self.to_local
        self.to_grid[:3, 3] -= 0.5
        self._scalar_data = None
        # packed words: their corner table (lookup.FaceWords; a benchmark's CellWords)
        self.corners = None
        # inside a march that reuses corners: a corner_cache.CellCache or FaceCache of the
        # last cell each lane read (loop state the march hands in and takes back; else None)
        self.cache = None
        self.float_table = False  # packed words read through the float32 [D, gradient] table
        # shaded lookups over packed words read the cell's x rows as words (benchmarks: off)
        self.row_reads = True
        # a slab of a bricked render (mi_opacorr.bricks): its words hold the layers from
        # z_origin on of the whole grid, whose frame (resolution, box, clamps) this keeps
        self.z_origin = int(getattr(volume, "z_origin", 0))
        self.slab_depth = (int(volume.words.resolution[2])
                           if self.compact and volume.words.resolution != resolution else None)
        self.refresh()

    def refresh(self) -> None:
        """Follow the volume's data after ``mi.traverse`` updated it (scalar variants copy)."""
        if self.scalar and not self.compact:
            self._scalar_data = mi.traverse(self.volume)["data"].array

    def data(self):
        """The grid values as a flat array (a gridvolume's read at render time, so updates
        apply) or the packed :class:`~mi_opacorr.storage.Words` of an ``opacorr_grid``."""
        if self.compact:
            return self.volume.words
        if self.scalar:
            return self._scalar_data
        return mi.traverse(self.volume)["data"].array

    def fits_float_table(self, budget_gib: float) -> bool:
        """Whether a packed grid's shaded lookups take the float32 path's ``[D, gradient]``
        table: where it stays in the caches (:data:`IN_CACHE_TABLE_BYTES`, measured: there
        16-byte packet gathers beat the packed words' 9 reads and their decoding) and within
        the lookup budget; not for a slab of a bricked render, nor 64-bit indexed words."""
        words = self.volume.words
        size = FLOAT_TABLE_BYTES * int(np.prod(words.resolution))
        return (not self.scalar and self.slab_depth is None and not words.wide
                and size <= min(IN_CACHE_TABLE_BYTES, budget_gib * 2**30))

    def unpacked(self):
        """A packed grid's values as a flat float32 device array in x-fastest order (the
        float table's input; bricks unpacked on the host)."""
        words = self.volume.words
        if words.bricks is None:
            return mi.Float(np.ascontiguousarray(words.values(), np.float32).ravel())
        lanes = np.asarray(words.words).view(words.layout.lane_type)
        values = unbrick(lanes, words.layout, words.resolution)
        return mi.Float(np.ascontiguousarray(values, np.float32).ravel())

    def values(self) -> np.ndarray:
        """The grid values ``[z, y, x]`` on the host: a gridvolume's as float32, linear packed
        words' in their stored type (a view). Bricked words have none: see :meth:`histogram`
        and :meth:`macro_ranges`."""
        if self.compact:
            return self.volume.words.values()
        return np.asarray(mi.traverse(self.volume)["data"], np.float32)[..., 0]

    def value_max(self) -> float:
        """The largest value (bricked words: the largest macro-cell maximum, the same)."""
        if self.compact and self.volume.words.ranges is not None:
            return float(self.volume.words.ranges[1].max())
        return float(self.values().max())

    def histogram(self) -> tuple[np.ndarray, np.ndarray | None]:
        """``(values, counts)`` for the transfer-function presets' window: the values
        themselves (``counts`` None), or a bricked grid's distinct values and counts."""
        if self.compact and self.volume.words.bricks is not None:
            return self.volume.words.histogram()
        return self.values(), None

    def macro_ranges(self) -> tuple[np.ndarray, np.ndarray]:
        """``(min, max)`` per empty-space-skipping macro cell (bricked: taken when packed)."""
        if self.compact and self.volume.words.ranges is not None:
            return self.volume.words.ranges
        return macro_ranges(self.values())

    def spacing(self) -> tuple[float, float, float]:
        return voxel_spacing(self.to_local, self.resolution)

    def jacobian(self) -> np.ndarray:
        """``d(grid coordinates) / d(world)``, 3x3: gradients go to world space by its
        transpose."""
        return self.to_grid[:3, :3]

    # ------------------------------------------------------------------ rays

    def world_to_grid(self, p) -> mi.Point3f:
        """World points -> grid coordinates (affine, constants baked in at trace time)."""
        pw = tuple(p) if self.scalar else (p.x, p.y, p.z)
        return mi.Point3f(*(affine_row(self.to_grid[i], pw, float(self.to_grid[i, 3]))
                            for i in range(3)))

    def ray_to_grid(self, ray: mi.Ray3f) -> tuple[mi.Point3f, mi.Vector3f]:
        """A world ray in grid coordinates; ``t`` keeps its world meaning."""
        G = self.to_grid
        ow = (ray.o.x, ray.o.y, ray.o.z)
        dw = (ray.d.x, ray.d.y, ray.d.z)
        o = [affine_row(G[i], ow, float(G[i, 3])) for i in range(3)]
        d = [affine_row(G[i], dw, 0.0) for i in range(3)]
        return mi.Point3f(*o), mi.Vector3f(*d)

    def ray_axes(self, ray: mi.Ray3f) -> tuple[int | None, int | None]:
        """``(exact, near)``: the grid axis every ray runs exactly along and the one every
        ray runs near (:func:`mi_opacorr.ray_axes.axes_of`; once a frame)."""
        return ray_axes.axes_of([self], ray)[0]

    def box_interval(self, o: mi.Point3f, d: mi.Vector3f) -> tuple[mi.Float, mi.Float]:
        """Slab test against the grid box ``[-1/2, n - 1/2]^3``: :func:`box_interval`."""
        return box_interval(o, d, [-0.5] * 3, [n - 0.5 for n in self.resolution])

    # ------------------------------------------------------------------ lookups

    def trilinear(self, data, g: mi.Point3f, width: int = 1):
        """Trilinear interpolation of the flat table ``data`` (``width`` floats per voxel)
        at grid coordinates ``g`` (own gathers: as fast as ``volume.eval_1``, the same
        convention, clamped at outer centres). ``g`` must not be NaN: the clip does not catch
        it and the gather would be unchecked."""
        if isinstance(data, Words):
            return self._trilinear_words(data, g)
        index, (fx, fy, fz) = self.cell(g)
        sx, sy, sz = self.corner_strides
        read = reader(data, width)

        def lerp_x(i):
            return dr.lerp(read(i), read(i + sx), fx)

        c0 = dr.lerp(lerp_x(index), lerp_x(index + sy), fy)
        c1 = dr.lerp(lerp_x(index + sz), lerp_x(index + sz + sy), fy)
        return dr.lerp(c0, c1, fz)

    def cell(self, g: mi.Point3f) -> tuple[mi.UInt32, list]:
        """The flat index of the lower corner of the cell holding ``g`` (clamped to the outer
        voxel centres) and the fractions ``(fx, fy, fz)`` within it."""
        index, frac, _ = self.cell_corner(g)
        return index, frac

    def cell_corner(self, g: mi.Point3f) -> tuple[mi.UInt32, list, list]:
        """:meth:`cell` and the lower corner's grid coordinates ``(x0, y0, z0)``."""
        index = mi.UInt32(0)
        frac, lower = [], []
        for n, stride, x in zip(self.resolution, self.axis_strides, g, strict=True):
            x = dr.clip(x, 0.0, n - 1.0)
            x0 = dr.minimum(dr.floor(x), max(n - 2.0, 0.0))
            frac.append(x - x0)
            lower.append(x0)
            index += mi.UInt32(x0) * stride
        return index, frac, lower

    def corner_terms(self, words: Words, g: mi.Point3f) -> tuple[list, list, list]:
        """Per axis, the storage-index terms of the cell's two corner coordinates (a voxel's
        index is the sum of its three terms: linear or bricked), the fractions within the
        cell and the lower corner's integer coordinates (clamped as :meth:`cell`)."""
        _, frac, lower = self.cell_corner(g)
        lower = [mi.UInt32(x0) for x0 in lower]
        return self.lower_terms(words, lower), frac, lower

    def address(self, words: Words, axis: int, coordinate):
        """:meth:`Words.address` of a whole-grid coordinate: a slab's words start at layer
        ``z_origin`` (the coordinate is kept inside the slab: its apron covers every read
        of the layers it owns, so the clamp only guards the gathers)."""
        if axis == 2 and self.slab_depth is not None:
            first = self.z_origin
            coordinate = dr.minimum(dr.maximum(coordinate, first),
                                    first + self.slab_depth - 1) - first
        return words.address(axis, coordinate)

    def _trilinear_words(self, words: Words, g: mi.Point3f):
        """:meth:`trilinear` of packed words (the same float operations, so the same value):
        8 reads, or the corner table's 2 (face words) or 1 (cell words); inside a march that
        reuses corners (:mod:`~mi_opacorr.corner_cache`), fewer: the last cell's corners
        (the same value), or along x one face (y and z first: within float rounding)."""
        if self.cache is None:
            terms, (fx, fy, fz), _ = self.corner_terms(words, g)
            return _interpolate_corners(self.corner_values(words, terms), fx, fy, fz)
        _, (fx, fy, fz), lower = self.cell_corner(g)
        if isinstance(self.cache, corner_cache.FaceCache):  # along x: fy, fz are constant
            faces, self.cache = corner_cache.shifted_faces(
                self.cache, lower[0], functools.partial(
                    self._face_value, words, self.lower_terms(words, lower), fy, fz))
            return dr.lerp(faces[0], faces[1], fx)
        values, self.cache = corner_cache.cached_corners(
            self.cache, lower, lambda lower: list(self.corner_values(
                words, self.lower_terms(words, lower)).values()))
        return _interpolate_corners(dict(zip(CORNERS, values, strict=True)), fx, fy, fz)

    def _face_value(self, words: Words, terms, fy, fz, ex: int, rows=None) -> tuple:
        """``(value, rows)``: the value at ``(fy, fz)`` on the cell's lower (``ex`` 0) or
        upper x face (:meth:`_face_values`), interpolated in y and z before x, unlike
        :meth:`trilinear` (x first), so it differs from it by float rounding (bounded in
        tests/test_corner_reuse.py)."""
        values, rows = self._face_values(words, terms, ex, rows)
        return _bilinear(values, fy, fz), rows

    def _face_values(self, words: Words, terms, ex: int, rows=None) -> tuple[list, object]:
        """``(values, rows)``: the 4 values of the cell's lower (``ex`` 0) or upper x face,
        ``(y + ey, z + ez)`` at ``ey + 2 ez`` (a face word's order): its face word, 4 reads
        of the words, or with ``rows`` (the :class:`~mi_opacorr.corner_cache.RowWords` a
        lane holds) from its rows' words, read where the lane holds others."""
        if rows is None and self.corners is not None:
            return self.corners.decode_face(words, self.corners.read(terms, ex)), None
        indices = [terms[0][ex] + terms[1][ey] + terms[2][ez] for _, ey, ez in
                   _face_corners(ex)]
        if rows is None:
            return [words.fetch(i) for i in indices], None
        held, rows = corner_cache.held_words(
            rows, word_index(words.layout, indices[0]), lambda: [
                dr.gather(mi.UInt32, words.words, word_index(words.layout, i))
                for i in indices])
        return [lane_value(w, words.layout, i) for w, i in zip(held, indices, strict=True)], rows

    def lower_terms(self, words: Words, lower: list) -> list:
        """:meth:`corner_terms`' ``terms`` from the lower corner's coordinates."""
        lower = [mi.UInt32(x0) for x0 in lower]
        return [(self.address(words, axis, c0), self.address(words, axis, c0 + int(n > 1)))
                for axis, (n, c0) in enumerate(zip(self.resolution, lower, strict=True))]

    def corner_values(self, words: Words, terms) -> dict:
        """The 8 corner values of a cell (:meth:`corner_terms`' ``terms``): from the grid's
        corner table where it has one, else 8 reads of the packed words."""
        if self.corners is not None:
            return dict(zip(CORNERS, self.corners.corners(words, terms), strict=True))
        return {e: words.fetch(terms[0][e[0]] + terms[1][e[1]] + terms[2][e[2]])
                for e in CORNERS}

    def corner_gradients(self, words: Words, g: mi.Point3f, stored=None) -> list:
        """Scheme 1 without a table: ``[D, dD/dx, dD/dy, dD/dz]`` (index units) trilinearly
        interpolated from the 8 cell corners, their central differences (one-sided at the
        border, 0 along an axis of one voxel) taken from 32 values of the packed words (read
        by rows where rows start at a word: :meth:`_row_columns`), or
        with ``stored`` (:func:`~mi_opacorr.lookup.gradient_words`) from 8 values and 8
        difference words: the same float operations as :meth:`pack_value_gradient_jit`'s
        table, so the same values."""
        if isinstance(self.cache, corner_cache.FaceCache):  # along x, the face shift
            _, (fx, fy, fz), lower = self.cell_corner(g)
            terms = self.lower_terms(words, lower)
            faces, self.cache = corner_cache.shifted_faces(
                self.cache, lower[0], lambda ex, rows: (
                    self._shaded_face(words, stored, terms, lower, fy, fz, ex), rows))
            return [dr.lerp(faces[0][i], faces[1][i], fx) for i in range(4)]
        if isinstance(self.cache, corner_cache.CellCache):  # the last cell's columns
            _, (fx, fy, fz), lower = self.cell_corner(g)

            def fetch(lower):
                lower = [mi.UInt32(x0) for x0 in lower]
                columns = self._corner_columns(words, self.lower_terms(words, lower), lower,
                                               stored)
                return [c[e] for c in columns for e in CORNERS]

            values, self.cache = corner_cache.cached_corners(self.cache, lower, fetch)
            columns = [dict(zip(CORNERS, values[8 * i:8 * i + 8], strict=True))
                       for i in range(4)]
            return [_interpolate_corners(c, fx, fy, fz) for c in columns]
        terms, (fx, fy, fz), lower = self.corner_terms(words, g)
        columns = self._corner_columns(words, terms, lower, stored)
        return [_interpolate_corners(c, fx, fy, fz) for c in columns]

    def _corner_columns(self, words: Words, terms, lower, stored) -> list[dict]:
        """The cell's 8 corner values and their 3 central differences (4 dicts by corner),
        as :meth:`corner_gradients` interpolates them."""
        if stored is not None:
            return [self.corner_values(words, terms)] + self._stored_differences(
                stored, terms, lower)
        if self._reads_rows(words):
            value, far = self._row_columns(words, terms, lower)
            beyond = lambda e, axis, term: far[axis][e]  # noqa: E731
        else:
            value = self.corner_values(words, terms)

            def beyond(e, axis, term):  # the voxel on ``axis`` at ``term`` from corner e
                parts = [terms[a][e[a]] for a in range(3)]
                parts[axis] = term
                return words.fetch(parts[0] + parts[1] + parts[2])
        return [value] + [self._corner_differences(words, beyond, value, axis, lower[axis])
                          for axis in range(3)]

    def _reads_rows(self, words: Words) -> bool:
        """Whether a lookup reads the packed words by rows (:func:`~.storage.row_values`):
        words whose rows start at a word (``rows_share_words``), no corner table, more than
        one voxel along x, and :attr:`row_reads` (benchmarks turn it off)."""
        return (self.row_reads and self.corners is None and self.resolution[0] > 1
                and words.rows_share_words)

    def _row_columns(self, words: Words, terms, lower) -> tuple[dict, list]:
        """``(value, far)``: the 8 corner values and, per axis, the voxel beyond each corner
        (``far[axis][e]``, :meth:`_corner_differences`' ``beyond``), read by rows: the
        cell's 4 x rows ``x0 - 1 .. x0 + 2`` from the words of their ends (4 consecutive x
        lie in at most 2 words at 8 bits, 3 at 16: the middle one too), the 8 rows beyond
        in y and z as pairs ``x0, x0 + 1``. The same values as 32 reads."""
        _, _, before, after = self._beyond(words, 0, lower[0])
        xs = (before, terms[0][0], terms[0][1], after)  # the x terms of an x row's voxels
        held = (0, 3) if words.layout.bits == 8 else (0, 2, 3)
        value, far = {}, [{}, {}, {}]
        for ey, ez in ((0, 0), (1, 0), (0, 1), (1, 1)):
            row = row_values(words, terms[1][ey] + terms[2][ez], xs, held)
            value[(0, ey, ez)], value[(1, ey, ez)] = row[1], row[2]
            far[0][(0, ey, ez)], far[0][(1, ey, ez)] = row[0], row[3]
        for axis in (1, 2):
            if self.resolution[axis] == 1:  # no differences along it (0)
                continue
            other = 3 - axis  # the row's other axis: y rows' z, z rows' y
            beyond = self._beyond(words, axis, lower[axis])[2:]
            for side in (0, 1):
                for eo in (0, 1):
                    base = beyond[side] + terms[other][eo]
                    pair = row_values(words, base, xs[1:3], (0, 1))
                    for ex in (0, 1):
                        e = [ex, 0, 0]
                        e[axis], e[other] = side, eo
                        far[axis][tuple(e)] = pair[ex]
        return value, far

    def _shaded_face(self, words: Words, stored, terms, lower, fy, fz, ex: int
                     ) -> mi.Vector4f:
        """``[D, dD/dx, dD/dy, dD/dz]`` at ``(fy, fz)`` on the cell's lower (``ex`` 0) or
        upper x face, from its face word and its 4 gradient words (the face shift of
        :meth:`corner_gradients`): y and z before x, as :meth:`_face_value`."""
        face = _face_corners(ex)
        differences = [dr.gather(mi.UInt32, stored, terms[0][e[0]] + terms[1][e[1]]
                                 + terms[2][e[2]]) for e in face]
        columns = [self._face_values(words, terms, ex)[0]]
        for axis, n in enumerate(self.resolution):
            if n == 1:
                columns.append([0.0] * 4)
                continue
            c0 = lower[axis]
            halves = (dr.select(c0 > 0, 0.5, 1.0), dr.select(c0 < n - 2, 0.5, 1.0))
            columns.append([decode_difference(w, axis) * halves[e[axis]]
                            for w, e in zip(differences, face, strict=True)])
        return mi.Vector4f(*(_bilinear(c, fy, fz) for c in columns))

    def _stored_differences(self, stored, terms, lower) -> list[dict]:
        """The corners' central differences from the gradient words (8 reads instead of
        24): the stored difference over the span it covers, 2 inside, 1 at the border (the
        same halving as :meth:`_corner_differences`)."""
        words = {e: dr.gather(mi.UInt32, stored, terms[0][e[0]] + terms[1][e[1]]
                              + terms[2][e[2]]) for e in CORNERS}
        out = []
        for axis, n in enumerate(self.resolution):
            if n == 1:
                out.append({e: 0.0 for e in CORNERS})
                continue
            c0 = lower[axis]
            # x / 2 and x * 0.5 are the same float (both the rounded exact half): a multiply
            # instead of 24 divisions a sample
            halves = (dr.select(c0 > 0, 0.5, 1.0), dr.select(c0 < n - 2, 0.5, 1.0))
            out.append({e: decode_difference(words[e], axis) * halves[e[axis]]
                        for e in CORNERS})
        return out

    def _beyond(self, words: Words, axis: int, c0) -> tuple:
        """``(has_before, has_after, before, after)``: whether the voxels beyond the cell's
        corners on ``axis`` (lower corner at ``c0``) exist, and their address terms
        (:meth:`address`), clamped to the corners at the border."""
        n = self.resolution[axis]
        has_before, has_after = c0 > 0, c0 < n - 2
        before = self.address(words, axis, dr.select(has_before, c0 - 1, c0))
        after = self.address(words, axis, dr.select(has_after, c0 + 2, c0 + 1))
        return has_before, has_after, before, after

    def _corner_differences(self, words: Words, beyond, value: dict, axis: int, c0) -> dict:
        """The central differences along ``axis`` at the 8 corners of the cell whose lower
        corner sits at coordinate ``c0``: each corner's other corner on the axis, and the
        voxel beyond it where there is one (one-sided at the border), ``beyond(e, axis,
        term)``."""
        if self.resolution[axis] == 1:
            return {e: 0.0 for e in CORNERS}
        has_before, has_after, before, after = self._beyond(words, axis, c0)
        out = {}
        for e in CORNERS:
            other = list(e)
            other[axis] = 1 - e[axis]
            neighbour = value[tuple(other)]  # the cell's other corner on this axis
            if e[axis] == 0:
                out[e] = (neighbour - beyond(e, axis, before)) * dr.select(has_before, 0.5, 1.0)
            else:
                out[e] = (beyond(e, axis, after) - neighbour) * dr.select(has_after, 0.5, 1.0)
        return out

    def sample_gradient(self, data, g: mi.Point3f, step: float) -> list:
        """Scheme 2: central differences of the interpolated field at ``g`` with a step of
        ``step`` voxels, clamped to the outer voxel centres (one-sided there); index units."""
        out = []
        for axis, n in enumerate(self.resolution):
            if n == 1:
                out.append(0.0)
                continue
            x = dr.clip(g[axis], 0.0, n - 1.0)
            hi = dr.minimum(x + step, n - 1.0)
            lo = dr.maximum(x - step, 0.0)
            g_hi, g_lo = list(g), list(g)
            g_hi[axis], g_lo[axis] = hi, lo
            difference = self.trilinear(data, mi.Point3f(*g_hi)) - \
                self.trilinear(data, mi.Point3f(*g_lo))
            out.append(difference / (hi - lo))  # hi > lo wherever n > 1
        return out

    def reads_value_first(self, scheme: str, stored) -> bool:
        """Whether :meth:`value_then_gradient` applies: the ``grid`` scheme from packed words
        and their gradient words (``stored``), no corner reuse in this trace."""
        return (scheme == "grid" and self.compact and not self.float_table
                and stored is not None and self.cache is None)

    def value_then_gradient(self, words: Words, g: mi.Point3f, stored) -> tuple:
        """``(value, gradient)``: the value at ``g`` (its 8 corners read now) and
        ``gradient() -> world gradient`` reading the 8 gradient words when called (where
        the sample is visible: :func:`mi_opacorr.classification.classifier`'s ``lazy``).
        The same reads and float operations as :meth:`corner_gradients`, so the same
        values."""
        terms, (fx, fy, fz), lower = self.corner_terms(words, g)
        value = _interpolate_corners(self.corner_values(words, terms), fx, fy, fz)

        def gradient() -> mi.Vector3f:
            columns = self._stored_differences(stored, terms, lower)
            return self.world_gradient([_interpolate_corners(c, fx, fy, fz) for c in columns])

        return value, gradient

    def world_gradient(self, index_gradient) -> mi.Vector3f:
        """A gradient in index units to world units: ``J^T`` times it, ``J = d(grid) /
        d(world)`` (anisotropic and rotated voxels)."""
        jacobian = self.jacobian()
        return mi.Vector3f(*(affine_row(jacobian[:, k], index_gradient, 0.0)
                             for k in range(3)))

    def value_and_gradient(self, data, g: mi.Point3f, scheme: str, packed=None,
                           step: float = 1.0) -> tuple[mi.Float, mi.Vector3f]:
        """Data value and world-space gradient at grid coordinates ``g``: scheme ``grid``
        interpolates the ``packed`` ``[D, gradient]`` table (packed words: the same values
        from ``data`` and, if given, their stored differences ``packed``:
        :meth:`corner_gradients`), ``sample`` differences ``data`` with ``step`` voxels."""
        if scheme == "grid" and self.compact and not self.float_table:  # stored differences
            value, *index_gradient = self.corner_gradients(data, g, packed)
        elif scheme == "grid":
            value_gradient = self.trilinear(packed, g, 4)
            value = value_gradient[0]
            index_gradient = (value_gradient[1], value_gradient[2], value_gradient[3])
        else:
            value = self.trilinear(data, g)
            index_gradient = self.sample_gradient(data, g, step)
        return value, self.world_gradient(index_gradient)

    # ------------------------------------------------------------------ gradient tables

    def pack_value_gradient(self, grid: np.ndarray):  # grid: [z, y, x]
        """``[D, dD/dx, dD/dy, dD/dz]`` per voxel (index units), flat: a corner's value and
        gradient share one cache line (the ``grid`` scheme's table, built at load)."""
        values = np.asarray(grid, np.float64)
        packed = np.concatenate([values[..., None], central_differences(values)], -1)
        return device_array(packed.reshape(-1, 4))

    def pack_value_gradient_jit(self, data):
        """:meth:`pack_value_gradient` traced from the flat ``data`` (so it carries AD):
        central differences inside, one-sided at the border, 0 along an axis of one voxel."""
        n = dr.width(data)
        check_table_size(n)
        index = dr.arange(mi.UInt32, n)
        columns = [data]
        for size, stride in zip(self.resolution, self.axis_strides, strict=True):
            if size == 1:
                columns.append(dr.zeros(mi.Float, n))
                continue
            coordinate = (index // stride) % size
            has_lo, has_hi = coordinate > 0, coordinate < size - 1
            lo = dr.select(has_lo, index - stride, index)
            hi = dr.select(has_hi, index + stride, index)
            span = mi.Float(mi.UInt32(has_lo) + mi.UInt32(has_hi))
            columns.append((dr.gather(mi.Float, data, hi) - dr.gather(mi.Float, data, lo))
                           / span)
        packed = dr.zeros(mi.Float, 4 * n)
        for c, column in enumerate(columns):
            dr.scatter(packed, column, 4 * index + c)
        return packed


#: Entries a Dr.Jit array may hold (its sizes are 32-bit).
MAX_ARRAY_ENTRIES = 2**32 - 1


def check_table_size(voxels: int) -> None:
    """The ``grid`` scheme's float32 table holds 4 floats a voxel: refuse a gridvolume too
    large for one Dr.Jit array (1024^3 and up) in one line, with the ways out."""
    if 4 * voxels > MAX_ARRAY_ENTRIES:
        raise ValueError(
            f"opacorr: parameter 'gradient': the 'grid' scheme's float32 table of a gridvolume "
            f"of {voxels} voxels needs {4 * voxels} entries, more than one Dr.Jit array holds "
            f"({MAX_ARRAY_ENTRIES}); read the volume as an opacorr_grid "
            "(mi_opacorr.load_volume(...).plugin_dict()), or use gradient = 'sample'")


def read_plugin_volume(props: mi.Properties) -> tuple[mi.Volume, tuple[int, int, int]]:
    """The nested gridvolume or opacorr_grid and its resolution ``(nx, ny, nz)``, checked
    once at load (an opacorr_grid checked its data when it was packed)."""
    volume = props.get("volume", None)
    if volume is None:
        raise ValueError(
            "opacorr: parameter 'volume' is required: nest a <volume type=\"gridvolume\" "
            "name=\"volume\"> or a <texture type=\"opacorr_grid\" name=\"volume\"> (dict "
            "key 'volume', e.g. mi_opacorr.load_volume(path).plugin_dict()) in the integrator"
        )
    if getattr(volume, "is_opacorr_grid", False):
        return volume, tuple(volume.resolution)
    if not isinstance(volume, mi.Volume) or "data" not in mi.traverse(volume):
        raise ValueError(f"opacorr: parameter 'volume' must be a gridvolume or an "
                         f"opacorr_grid, got {volume!r}")
    values = np.asarray(mi.traverse(volume)["data"], np.float32)
    if values.ndim != 4 or values.shape[-1] != 1:
        raise ValueError(
            "opacorr: parameter 'volume' must hold a single-channel grid, got data of "
            f"shape {values.shape} (z, y, x, channels)"
        )
    bad = ~np.isfinite(values)
    if bad.any():
        z, y, x, _ = np.argwhere(bad)[0]
        raise ValueError(
            f"opacorr: parameter 'volume' holds {int(bad.sum())} NaN/Inf values "
            f"(first at z={z}, y={y}, x={x}); the data must be finite"
        )
    return volume, tuple(int(n) for n in values.shape[2::-1])
