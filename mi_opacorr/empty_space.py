"""Empty space under the transfer function: which macro cells of 4^3 voxels (and their
apron) can hold no sample with opacity, how far each lies from one that can, and the box of
those that can. The march uses them to step over empty space without changing a single
sample (:mod:`mi_opacorr.march`: the ray clip to :attr:`MacroGrid.visible` and the steps of
:meth:`MacroGrid.empty_steps`)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .grid import INF, is_scalar_variant
from .storage import MACRO_CELL

#: The largest empty-cube radius, in macro cells, a skip looks up (64 cells: 256 voxels): a
#: cell's stored distance is capped there, which bounds the load-time dilations.
MAX_EMPTY_DISTANCE = 64

#: Cells a row word holds: bit ``c % 32`` of word ``c // 32`` of a row is cell ``c`` along
#: it, set where the cell is not empty (:meth:`MacroGrid.row_words`).
ROW_WORD_CELLS = 32


def empty_distances(empty: np.ndarray, cap: int = MAX_EMPTY_DISTANCE) -> np.ndarray:
    """Per macro cell ``[cz, cy, cx]``, its Chebyshev distance in cells to the nearest cell
    that is not empty, capped at ``cap`` (0: the cell is not empty; ``r >= 1``: every cell
    within ``r - 1`` of it is empty, a cube a ray may cross in one skip). Cells beyond the
    grid count as empty (no sample lies there). Exact, by repeated 3^3 dilations."""
    empty = np.asarray(empty, bool)
    distance = np.where(empty, cap, 0).astype(np.uint32)
    covered = ~empty
    if not covered.any():
        return distance  # nothing visible: every cell at the cap
    for r in range(1, cap + 1):
        grown = covered.copy()
        for axis in range(3):  # a 3^3 maximum filter, one axis at a time
            shifted = grown.copy()
            lead = [slice(None)] * 3
            lag = [slice(None)] * 3
            lead[axis], lag[axis] = slice(1, None), slice(None, -1)
            shifted[tuple(lead)] |= grown[tuple(lag)]
            shifted[tuple(lag)] |= grown[tuple(lead)]
            grown = shifted
        distance[~covered] = r
        if grown.all():
            break
        covered = grown
    return distance


class MacroGrid:
    """The empty macro cells of a grid under the current transfer function, on the device:
    per cell ``[cz, cy, cx]`` its distance to the nearest cell that is not empty
    (:func:`empty_distances`; 0: not empty), for the march to step over whole unit steps
    whose samples all lie in a cube of empty cells; and the box of the cells that are not,
    outside which no sample has opacity (:attr:`visible`, in grid coordinates)."""

    def __init__(self, empty: np.ndarray, cell: int = MACRO_CELL, z_origin: int = 0,
                 z_cells: int | None = None, resolution=None) -> None:
        self.cell = cell
        self.dims = tuple(int(n) for n in empty.shape[::-1])  # (cx, cy, cz)
        # a slab's cells start at cell layer z_origin of a grid of z_cells layers
        self.z_origin = z_origin
        self.z_cells = self.dims[2] if z_cells is None else z_cells
        self.fraction = float(np.mean(empty))
        # a slab's cubes stop at its cells (cap 1: its neighbours' cells are not known here)
        slab = z_origin != 0 or self.z_cells != self.dims[2]
        self.distances = empty_distances(empty, 1 if slab else MAX_EMPTY_DISTANCE)
        self.visible = None if slab or resolution is None else visible_box(
            empty, cell, resolution)
        flat = np.ascontiguousarray(self.distances, np.uint32).ravel()
        self.flags = flat if is_scalar_variant() else mi.UInt32(flat)
        self.slab = slab
        self._rows = {}  # axis -> its row words (row_words), made on first use

    def empty_steps(self, o: mi.Point3f, d: mi.Vector3f, t_first, t_last, step: float):
        """``(steps, occupied_until)``: whole unit steps, from the one whose first sample is
        at ``t_first`` (its last at ``t_last``), whose samples all lie in the cube of empty
        cells around the cell holding ``t_first``'s sample (0 where that cell is not empty
        or the step leaves the cube); and where the cell is not empty, the ray's ``t`` at
        which it leaves that cell (-inf elsewhere): no step that starts before it can skip,
        so the march looks up again only from there."""
        g = o + t_first * d
        index = mi.UInt32(0)
        stride = 1
        cells = []
        for axis, n in enumerate(self.dims):
            whole = self.z_cells if axis == 2 else n
            c = dr.clip(dr.floor((g[axis] + 0.5) * (1.0 / self.cell)), 0.0, whole - 1.0)
            local = c if axis < 2 or whole == n else dr.clip(c - self.z_origin, 0.0, n - 1.0)
            index += mi.UInt32(local) * stride
            stride *= n
            cells.append(c)
        radius = mi.Float(dr.gather(mi.UInt32, self.flags, index))  # 0: not empty
        reach = dr.maximum(radius, 1.0)  # a cell that is not empty: its own faces
        t_exit = mi.Float(INF)
        for axis in range(3):
            # the cube's face the ray leaves through, in grid coordinates
            c = cells[axis]
            face = dr.select(d[axis] > 0.0, (c + reach) * self.cell - 0.5,
                             (c - reach + 1.0) * self.cell - 0.5)
            along = d[axis] != 0.0
            t_axis = (face - o[axis]) / dr.select(along, d[axis], 1.0)
            t_exit = dr.minimum(t_exit, dr.select(along, t_axis, INF))
        inside = t_last <= t_exit
        steps = dr.floor((t_exit - t_last) * (1.0 / step)) + 1.0
        empty = radius > 0.0
        return (dr.select(empty & inside, mi.UInt32(dr.minimum(steps, 2.0**31)), 0),
                dr.select(empty, -INF, t_exit))

    def row_words(self, axis: int) -> mi.UInt32:
        """The cells of each row along grid ``axis`` as bits (:data:`ROW_WORD_CELLS` a
        word, set where a cell is not empty; :meth:`words_per_row` words a row, rows
        ordered by the other two cell indices, the lower axis fastest): what a ray running
        exactly along ``axis`` steps over empty cells by without a lookup a step. Made once
        an axis (the same kernel input every frame)."""
        if axis not in self._rows:
            # distance 0: not empty (a slab's too, whose cap is 1)
            occupied = np.moveaxis(self.distances == 0, 2 - axis, -1)  # (..., cells along it)
            pad = -occupied.shape[-1] % ROW_WORD_CELLS
            bits = np.pad(occupied, [(0, 0), (0, 0), (0, pad)])
            words = np.packbits(bits.reshape(-1, ROW_WORD_CELLS), axis=-1, bitorder="little")
            self._rows[axis] = mi.UInt32(np.ascontiguousarray(words).view("<u4").ravel())
        return self._rows[axis]

    def words_per_row(self, axis: int) -> int:
        return -(-self.dims[axis] // ROW_WORD_CELLS)

    def row_first_word(self, axis: int, o: mi.Point3f) -> mi.UInt32:
        """The index of the first row word of the row a ray along ``axis`` from ``o`` runs
        in (its other coordinates constant)."""
        first, second = (a for a in range(3) if a != axis)
        index = [mi.UInt32(dr.clip(dr.floor((o[a] + 0.5) * (1.0 / self.cell)), 0.0,
                                   self.dims[a] - 1.0)) for a in (first, second)]
        return (index[0] + index[1] * self.dims[first]) * self.words_per_row(axis)

    def row_cell(self, axis: int, g_axis) -> mi.UInt32:
        """The cell along ``axis`` of grid coordinate ``g_axis``."""
        return mi.UInt32(dr.clip(dr.floor((g_axis + 0.5) * (1.0 / self.cell)), 0.0,
                                 self.dims[axis] - 1.0))

    def row_empty_steps(self, axis: int, word: mi.UInt32, cell: mi.UInt32, o: mi.Point3f,
                        d: mi.Vector3f, t_last, step: float) -> tuple:
        """:meth:`empty_steps` for a ray running exactly along ``axis`` whose step starts in
        ``cell`` (:meth:`row_cell`), ``word`` the row word holding it: the unit steps whose
        samples all lie in the run of empty cells from it on, in the ray's direction, to
        the word's end at most (0 where the cell is not empty or the step leaves the run),
        and where the cell is not empty, the ray's ``t`` at which it leaves it (-inf
        elsewhere)."""
        bit = cell & (ROW_WORD_CELLS - 1)
        forward = d[axis] > 0.0
        ahead = word >> bit  # bit 0: this cell; higher: the cells after it along +axis
        behind = word << (ROW_WORD_CELLS - 1 - bit)  # top bit: this cell; lower: before it
        run = dr.select(forward, dr.minimum(dr.tzcnt(ahead), ROW_WORD_CELLS - bit),
                        dr.minimum(dr.lzcnt(behind), bit + 1))
        c = mi.Float(cell)
        reach = mi.Float(dr.maximum(run, 1))  # a cell that is not empty: its own faces
        face = dr.select(forward, (c + reach) * self.cell - 0.5,
                         (c - reach + 1.0) * self.cell - 0.5)
        t_exit = (face - o[axis]) / dr.select(d[axis] != 0.0, d[axis], 1.0)
        steps = dr.floor((t_exit - t_last) * (1.0 / step)) + 1.0
        empty = run > 0
        return (dr.select(empty & (t_last <= t_exit), mi.UInt32(dr.minimum(steps, 2.0**31)), 0),
                dr.select(empty, -INF, t_exit))


def visible_box(empty: np.ndarray, cell: int, resolution) -> tuple | None:
    """``(lo, hi)`` per axis (x, y, z) in grid coordinates: the box of the macro cells that
    are not empty, within the grid's box ``[-1/2, n - 1/2]``; ``((0,)*3, (-1,)*3)`` (an
    empty box) where every cell is; None where it is the grid's whole box (nothing to
    clip)."""
    full = np.asarray(empty, bool)
    if full.all():
        return (0.0, 0.0, 0.0), (-1.0, -1.0, -1.0)
    lo, hi = [], []
    for axis, n in enumerate(resolution):  # grid axis x, y, z = array axis 2, 1, 0
        others = tuple(a for a in range(3) if a != 2 - axis)
        occupied = np.flatnonzero(~full.all(axis=others))
        lo.append(max(-0.5, occupied[0] * cell - 0.5))
        hi.append(min(n - 0.5, (occupied[-1] + 1) * cell - 0.5))
    if all(lo[a] <= -0.5 and hi[a] >= n - 0.5 for a, n in enumerate(resolution)):
        return None
    return tuple(lo), tuple(hi)
