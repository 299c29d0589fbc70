"""The grid in the data's own type: 8- and 16-bit values packed 4 or 2 to a 32-bit word,
everything else as float32 bits, all of it one ``UInt32`` array on the device.

Why words: on LLVM/AVX-512 a narrow ``UInt8`` or ``Float16`` gather costs 1.1-2.2x a float32
gather (no native byte gathers), while a 32-bit gather of the word holding the value, then a
shift and a mask, renders 8-bit data in 0.56-1.10x the float32 time at a quarter of its memory
(scripts/bench_storage.py, figures/bench_storage.csv). Storage is lossless: integers (or
integral floats) whose range spans fewer than 2^8 or 2^16 values are stored as
``value - offset`` with ``offset`` their minimum (signed 16-bit CT data included), so every
fetched value equals the float32 value exactly. Little-endian words: element ``4 w + k`` of an
8-bit grid is byte ``k`` of word ``w``.

Bricks: 8- and 16-bit grids are stored in bricks of ``BRICK^3`` voxels (x fastest inside a
brick, bricks x fastest), so a ray's consecutive samples stay in few cache lines whatever its
direction; the grid is padded to whole bricks by repeating its last voxels. Float32 grids stay
in linear order (their values array is then the data itself, for histograms). Packing reads
the grid in slabs of ``BRICK`` slices (a ``np.memmap`` from the readers is read with file reads,
so its pages never join the process) and writes the words into a numpy buffer that the
LLVM backend reads without a copy, taking the empty-space-skipping macro-cell ranges in the
same pass; the exact histogram of the stored integers is counted from the bricks when asked.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

#: Name of the plugin that holds a packed grid (:mod:`mi_opacorr.compact_grid`).
GRID_PLUGIN = "opacorr_grid"

#: Bits a stored value may take; 32 means float32 bit patterns.
STORAGE_BITS = (8, 16, 32)

#: Voxels per slab when a grid is checked or packed (bounds the temporaries to a few MiB).
CHUNK_VOXELS = 1 << 22

#: Voxels per axis of a storage brick (8^3 bytes for 8-bit data: 8 cache lines).
BRICK = 8

#: Voxels per axis of an empty-space-skipping macro cell: half a brick, so that the cells'
#: boxes (with their apron) follow a thin structure closer than whole bricks do (the CTs
#: under their window presets: 8^3 cells took 1.03-1.33x the time, median 1.13x,
#: bench_skip_branch on AMD Zen 3; the cell lookup costs the same either way). The
#: distances table then has 1/64 of the voxels' entries.
MACRO_CELL = 4

#: Voxels a macro cell's value range covers beyond its faces: a trilinear lookup inside it
#: reads one voxel past them. That leaves half a voxel for the float rounding of sample
#: positions: a sample up to half a voxel outside the cell (its faces lie on voxel midpoints)
#: still reads only the cell's and its apron's voxels (a second apron voxel, as before,
#: marked more cells non-empty for nothing: the window presets' frames 1.07-1.09x slower
#: over 8^3 cells, measured ad hoc on AMD Zen 3).
MACRO_APRON = 1


def macro_ranges(values: np.ndarray, cell: int = MACRO_CELL, apron: int = MACRO_APRON
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(min, max)`` per macro cell ``[cz, cy, cx]`` of a grid ``values[z, y, x]``: cell
    ``I`` covers voxels ``I cell - apron .. (I + 1) cell - 1 + apron`` (clamped) on each
    axis, so every sample taken inside the cell interpolates values within its range."""
    lo = hi = np.asarray(values)
    for axis in range(3):  # separable: a box's min is the min of its per-axis mins
        # the first pass reads the grid in slices; the later ones, 1/cell of it, by blocks
        reduce_axis = _cell_reduce if axis == 0 else _cell_reduce_blocks
        lo = reduce_axis(lo, axis, cell, apron, np.min)
        hi = reduce_axis(hi, axis, cell, apron, np.max)
    return lo, hi


def _cell_reduce(values: np.ndarray, axis: int, cell: int, apron: int, reduce) -> np.ndarray:
    """``reduce`` over each cell's slab (with its apron) along ``axis``: slices of the input,
    never a padded copy of it (the first pass reads the full grid; its output is 1/cell)."""
    n = values.shape[axis]
    parts = []
    for c in range(-(-n // cell)):
        index = [slice(None)] * values.ndim
        index[axis] = slice(max(c * cell - apron, 0), min((c + 1) * cell + apron, n))
        parts.append(reduce(values[tuple(index)], axis=axis))
    return np.stack(parts, axis=axis)


def _cell_reduce_blocks(values: np.ndarray, axis: int, cell: int, apron: int,
                        reduce) -> np.ndarray:
    """:func:`_cell_reduce` by whole blocks (a copy of the input, for small inputs): each
    cell's reduction, combined with the last ``apron`` voxels of the cell before and the first
    ``apron`` of the cell after; the last cell is padded with copies of the last voxel, which
    change no min or max."""
    v = np.moveaxis(np.asarray(values), axis, -1)
    n = v.shape[-1]
    cells = -(-n // cell)
    if cells * cell > n:
        v = np.concatenate([v, np.repeat(v[..., -1:], cells * cell - n, axis=-1)], axis=-1)
    blocks = v.reshape(*v.shape[:-1], cells, cell)
    out = reduce(blocks, axis=-1)
    if apron:
        combine = np.minimum if reduce is np.min else np.maximum
        head, tail = reduce(blocks[..., :apron], axis=-1), reduce(blocks[..., -apron:], axis=-1)
        out[..., 1:] = combine(out[..., 1:], tail[..., :-1])
        out[..., :-1] = combine(out[..., :-1], head[..., 1:])
    return np.moveaxis(out, -1, axis)


if sys.byteorder != "little":  # the packed words are read as little-endian bytes
    raise ImportError("mi_opacorr.storage: packed grids need a little-endian machine")
assert BRICK % MACRO_CELL == 0, "a brick row holds whole layers of macro cells"


@dataclass(frozen=True)
class Layout:
    """How one voxel is stored: ``bits`` per value and the ``offset`` added when read
    (``value = stored + offset``; float32 bits when ``bits == 32``)."""

    bits: int
    offset: float = 0.0

    @property
    def per_word(self) -> int:
        return 32 // self.bits

    @property
    def word_shift(self) -> int:
        """log2(values per word): a stored element's word index is its index >> this."""
        return self.per_word.bit_length() - 1

    @property
    def lane_type(self):
        return {8: np.uint8, 16: np.uint16, 32: np.float32}[self.bits]


# --------------------------------------------------------------------------- reading


def slab(values: np.ndarray, z0: int, z1: int) -> np.ndarray:
    """Slices ``z0:z1`` of a grid ``[z, y, x]``: a ``np.memmap`` is read with a file read
    (its mapped pages would stay resident and count towards the process's memory)."""
    z0, z1 = max(z0, 0), min(z1, values.shape[0])
    if isinstance(values, np.memmap) and values.filename and values.flags.c_contiguous:
        plane = values.shape[1] * values.shape[2]
        return np.fromfile(values.filename, values.dtype, (z1 - z0) * plane,
                           offset=values.offset + z0 * plane * values.itemsize
                           ).reshape(z1 - z0, *values.shape[1:])
    return np.asarray(values[z0:z1])


def slabs(values: np.ndarray, depth: int = BRICK):
    """``(z0, slab)`` over the grid, ``depth`` slices at a time."""
    for z0 in range(0, values.shape[0], depth):
        yield z0, slab(values, z0, z0 + depth)


def layout_for(values: np.ndarray) -> Layout:
    """The smallest lossless layout of ``values``: 8 or 16 bits for integers (or integral
    floats) spanning fewer than 2^8 or 2^16 values, float32 otherwise."""
    if values.dtype.kind not in "uifb" or values.size == 0:
        raise ValueError(f"grid values must be numbers, got dtype {values.dtype}")
    if values.dtype in (np.uint8, np.bool_):
        return Layout(8)  # what the scan below finds, without reading the grid
    low, high = np.inf, -np.inf
    for _, part in slabs(values, _slab_depth(values)):
        if values.dtype.kind == "f" and not _integral(part):
            return Layout(32)
        low, high = min(low, float(part.min())), max(high, float(part.max()))
    for bits in (8, 16):
        if low >= 0.0 and high < 2**bits:
            return Layout(bits)
        if high - low < 2**bits:  # e.g. signed CT values: stored above their minimum
            return Layout(bits, low)
    return Layout(32)


def _slab_depth(values: np.ndarray) -> int:
    """Slices per slab of about CHUNK_VOXELS voxels."""
    return max(1, CHUNK_VOXELS // max(1, values.shape[1] * values.shape[2]))


def _integral(values: np.ndarray) -> bool:
    """Every value finite, a whole number and below 2^24 (so float32 holds it exactly)."""
    return bool(np.all(np.isfinite(values)) and np.all(np.abs(values) < 2**24)
                and np.all(values == np.round(values)))


def check_finite(where: str, values: np.ndarray) -> None:
    """One line naming the first NaN/Inf voxel of a float grid."""
    if values.dtype.kind != "f":
        return
    for z0, part in slabs(values, _slab_depth(values)):
        bad = ~np.isfinite(part)
        if bad.any():
            z, y, x = np.unravel_index(int(np.argmax(bad)), part.shape)
            raise ValueError(f"{where} holds NaN/Inf values (first at z={z0 + z}, y={y}, "
                             f"x={x}); the data must be finite")


# --------------------------------------------------------------------------- packing


def pack(values: np.ndarray, layout: Layout) -> np.ndarray:
    """``values`` (any shape, flattened in C order) as little-endian ``uint32`` words, in
    linear order (float32 grids, scalar variants)."""
    flat = np.asarray(values).reshape(-1)
    if layout.bits == 32:
        return np.ascontiguousarray(flat, np.float32).view(np.uint32)
    per_word = layout.per_word
    if (flat.dtype == layout.lane_type and not layout.offset and flat.size % per_word == 0
            and flat.flags.c_contiguous):
        return flat.view(np.uint32)  # already packed: no copy (1 byte a voxel stays 1)
    words = np.zeros(-(-flat.size // per_word), np.uint32)
    lanes = words.view(layout.lane_type)
    for start in range(0, flat.size, CHUNK_VOXELS):  # no full-size temporary
        part = flat[start:start + CHUNK_VOXELS]
        lanes[start:start + part.size] = part - layout.offset if layout.offset else part
    return words


def unpack(words: np.ndarray, layout: Layout, count: int) -> np.ndarray:
    """Linear words' values as they are read back, float64 (the twin of :func:`fetch`)."""
    lanes = np.asarray(words, np.uint32).view(layout.lane_type)[:count]
    return lanes.astype(np.float64) + (layout.offset if layout.bits < 32 else 0.0)


def stored_values(words: np.ndarray, layout: Layout, count: int) -> np.ndarray:
    """Linear words' values in their narrowest exact numpy type (a view where the offset is
    0): what histograms and macro cells read without a float copy of the grid."""
    lanes = words.view(layout.lane_type)[:count]
    if layout.bits == 32 or layout.offset == 0.0:
        return lanes
    return lanes.astype(np.int32) + int(layout.offset)


def brick_counts(resolution: tuple[int, int, int]) -> tuple[int, int, int]:
    """Bricks along x, y, z."""
    return tuple(-(-n // BRICK) for n in resolution)


def pack_bricks(values: np.ndarray, layout: Layout, lanes: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Write ``values[z, y, x]`` (8 or 16 bits) into ``lanes`` (the words viewed as bytes or
    shorts, one brick after another) and return the macro-cell ranges ``(lo, hi)``
    ``[cz, cy, cx]``, taken in the same pass (:class:`CellLayerRanges`)."""
    nz, ny, nx = values.shape
    bx, by, bz = brick_counts((nx, ny, nz))
    brick_row = by * bx * BRICK**3
    # a brick's x row (BRICK lanes: 8 or 16 bytes) moves as 64-bit elements: the transpose
    # copies 8x fewer elements
    wide = layout.bits * BRICK // 64
    cell_layers = CellLayerRanges(nz)
    for z0, core in slabs(values, BRICK):  # one brick row at a time: memory = one row
        cz = z0 // BRICK
        stored = (core - layout.offset if layout.offset else core).astype(layout.lane_type,
                                                                           copy=False)
        widths = ((0, BRICK - core.shape[0]), (0, by * BRICK - ny), (0, bx * BRICK - nx))
        if any(w for _, w in widths):
            stored = np.pad(stored, widths, mode="edge")
        rows = stored.view(np.uint64).reshape(BRICK, by, BRICK, bx, wide)
        target = lanes[cz * brick_row:(cz + 1) * brick_row].view(np.uint64)
        target.reshape(by, bx, BRICK, BRICK, wide)[...] = rows.transpose(1, 3, 0, 2, 4)
        cell_layers.add(z0, core)
        del core, stored, rows  # before the next row is read
    return cell_layers.ranges()


class CellLayerRanges:
    """The macro-cell ranges of a grid read a slab of slices at a time, in z order: each
    layer of cells spans its MACRO_CELL slices and MACRO_APRON slices on either side, which
    may lie in the slab before or after; a layer is reduced over y and x once its last slice
    is read. Memory: a few ``[1, y, x]`` planes."""

    def __init__(self, depth: int) -> None:
        self.depth = depth
        self.pending = {}  # cell layer -> its (lo, hi) planes so far
        self.lo, self.hi = [], []

    def add(self, z0: int, part: np.ndarray) -> None:
        """Slices ``z0 .. z0 + len(part)`` of the grid, after those before them."""
        z1 = z0 + part.shape[0]
        first = max(0, (z0 - MACRO_APRON) // MACRO_CELL)
        last = min(-(-self.depth // MACRO_CELL), (z1 - 1 + MACRO_APRON) // MACRO_CELL + 1)
        for layer in range(first, last):
            a = max(layer * MACRO_CELL - MACRO_APRON, z0)
            b = min((layer + 1) * MACRO_CELL + MACRO_APRON, z1)
            if a >= b:
                continue
            planes = _plane_range(part[a - z0:b - z0])
            known = self.pending.get(layer)
            self.pending[layer] = planes if known is None else _combine_ranges(known, planes)
        for layer in sorted(self.pending):  # layers whose last slice has been read
            if min((layer + 1) * MACRO_CELL + MACRO_APRON, self.depth) <= z1:
                _finish_cell_ranges(self.pending.pop(layer), self.lo, self.hi)

    def ranges(self) -> tuple[np.ndarray, np.ndarray]:
        assert not self.pending, "every slice of the grid is read before its ranges"
        return np.concatenate(self.lo), np.concatenate(self.hi)


def _plane_range(part: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(min, max)`` of a slab part along z, as ``[1, y, x]`` planes (copies)."""
    return part.min(axis=0, keepdims=True), part.max(axis=0, keepdims=True)


def _combine_ranges(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray]:
    return np.minimum(a[0], b[0]), np.maximum(a[1], b[1])


def _finish_cell_ranges(planes: tuple, lo_rows: list, hi_rows: list) -> None:
    """One brick row's ``[1, y, x]`` range planes reduced to its macro cells, appended."""
    lo, hi = planes
    for axis in (1, 2):
        lo = _cell_reduce_blocks(lo, axis, MACRO_CELL, MACRO_APRON, np.min)
        hi = _cell_reduce_blocks(hi, axis, MACRO_CELL, MACRO_APRON, np.max)
    lo_rows.append(lo)
    hi_rows.append(hi)


#: Lanes counted at a time: ``np.bincount`` widens its input to 64-bit integers (512 KiB
#: here; a slab worker's heap keeps its largest temporary: bench_slab_files).
HISTOGRAM_PART = 1 << 16


def brick_histogram(lanes: np.ndarray, layout: Layout, resolution,
                    brick_rows: range | None = None) -> np.ndarray:
    """Exact counts of every stored value (``counts[v]``: voxels of value ``v + offset``),
    padding excluded, one brick row at a time (``brick_rows``: those brick rows only)."""
    nx, ny, nz = resolution
    bx, by, bz = brick_counts(resolution)
    brick_row = by * bx * BRICK**3
    counts = np.zeros(2**layout.bits, np.int64)
    for cz in range(bz) if brick_rows is None else brick_rows:
        row = lanes[cz * brick_row:(cz + 1) * brick_row]
        if nx % BRICK == 0 and ny % BRICK == 0 and (cz + 1) * BRICK <= nz:  # no padding
            for start in range(0, row.size, HISTOGRAM_PART):  # bincount widens to int64
                counts += np.bincount(row[start:start + HISTOGRAM_PART], minlength=counts.size)
            continue
        bricks = row.reshape(by, bx, BRICK, BRICK, BRICK)
        rows = bricks.transpose(2, 0, 3, 1, 4).reshape(BRICK, by * BRICK, bx * BRICK)
        depth = min(BRICK, nz - cz * BRICK)
        counts += np.bincount(rows[:depth, :ny, :nx].reshape(-1), minlength=counts.size)
    return counts


def unbrick(lanes: np.ndarray, layout: Layout, resolution) -> np.ndarray:
    """Bricked lanes back to ``[z, y, x]`` float64 values (the twin of the bricked reads)."""
    nx, ny, nz = resolution
    bx, by, bz = brick_counts(resolution)
    bricks = np.asarray(lanes)[:bx * by * bz * BRICK**3].reshape(bz, by, bx, BRICK, BRICK,
                                                                 BRICK)
    grid = bricks.transpose(0, 3, 1, 4, 2, 5).reshape(bz * BRICK, by * BRICK, bx * BRICK)
    return grid[:nz, :ny, :nx].astype(np.float64) + layout.offset


# --------------------------------------------------------------------------- device reads


def fetch(words, layout: Layout, index) -> mi.Float:
    """The value of stored element ``index`` from the device words: one 32-bit gather, then
    a shift and a mask (8/16 bits) or a bit cast (float32); the offset added where nonzero.
    ``index`` may be 64-bit (grids of more than 2^32 elements): the word index is 32-bit."""
    if layout.bits == 32:
        return dr.reinterpret_array(mi.Float, dr.gather(mi.UInt32, words, index))
    return lane_value(dr.gather(mi.UInt32, words, word_index(layout, index)), layout, index)


def word_index(layout: Layout, index) -> mi.UInt32:
    """The 32-bit word of a packed (8/16-bit) layout holding stored element ``index``."""
    return mi.UInt32(index >> layout.word_shift)


def lane_value(word: mi.UInt32, layout: Layout, index) -> mi.Float:
    """Stored element ``index``'s value from its word (:func:`word_index`'s)."""
    lane_bits = layout.bits.bit_length() - 1  # log2(bits): 3 or 4
    shift = mi.UInt32(index & (layout.per_word - 1)) << lane_bits
    value = mi.Float((word >> shift) & ((1 << layout.bits) - 1))
    return value + layout.offset if layout.offset else value


#: Storage indices above this many elements are 64-bit (a UInt32 index wraps at 2^32).
WIDE_INDEX_LANES = 2**32 - 1

#: Words one Dr.Jit array holds (its sizes are 32-bit).
MAX_WORDS = 2**32 - 1


class Words:
    """A grid's device words, their layout and order (linear, or bricks): the table the
    trilinear lookups read through :meth:`address` and :meth:`fetch`."""

    def __init__(self, words, layout: Layout, resolution: tuple[int, int, int],
                 bricked: bool = False, ranges: tuple | None = None) -> None:
        if layout.bits not in STORAGE_BITS:
            raise ValueError(f"storage bits must be one of {STORAGE_BITS}, got {layout.bits}")
        if bricked and layout.bits == 32:
            raise ValueError("float32 grids are stored in linear order, not in bricks")
        if bricked and ranges is None:
            raise ValueError("bricked words come with their macro-cell ranges")
        self.layout, self.resolution, self.ranges = layout, tuple(resolution), ranges
        self.bricks = brick_counts(resolution) if bricked else None
        lanes = (int(np.prod(self.bricks)) * BRICK**3 if bricked
                 else int(np.prod(resolution)))
        need, width = -(-lanes // layout.per_word), len(words)
        if width < need:
            raise ValueError(f"{lanes} voxels at {layout.bits} bits need {need} words, "
                             f"got {width}")
        self.scalar = mi.variant().startswith("scalar")
        # storage indices beyond 32 bits (8-bit grids above 2^32 voxels: 2048^3) are
        # computed in 64 bits; the words themselves stay one Dr.Jit array (< 2^32 words)
        self.wide = lanes > WIDE_INDEX_LANES and not self.scalar
        if self.scalar:  # scalar variants read plain floats, in linear order
            host = np.asarray(words, np.uint32)
            values = (unbrick(host.view(layout.lane_type), layout, resolution).ravel()
                      if bricked else unpack(host, layout, lanes))
            self.words = values.astype(np.float32)
            self.bricks = None
        else:
            self.words = words if isinstance(words, mi.UInt32) else mi.UInt32(words)
            dr.eval(self.words)
        nx, ny, _ = resolution
        bx, by, _ = self.bricks or (1, 1, 1)
        b3 = BRICK**3  # a brick's voxels; bricks are stored x fastest
        self._brick_strides = (b3, b3 * bx, b3 * bx * by)
        self._linear_strides = (1, nx, nx * ny)

    @property
    def lanes(self) -> int:
        """Stored elements: the voxels, plus bricks' padding and a last word's spare lanes
        (scalar variants hold the voxels unpacked)."""
        if self.scalar:
            return len(self.words)
        return self.layout.per_word * dr.width(self.words)

    @property
    def nbytes(self) -> int:
        return 4 * (dr.width(self.words) if not self.scalar else len(self.words))

    def address(self, axis: int, coordinate):
        """The part of a voxel's storage index that its integer ``coordinate`` on ``axis``
        contributes (storage index = the sum over the three axes)."""
        if self.wide:
            coordinate = mi.UInt64(coordinate)
        if self.bricks is None:
            return coordinate * self._linear_strides[axis]
        inner = (1, BRICK, BRICK * BRICK)[axis]
        shift = BRICK.bit_length() - 1
        return ((coordinate >> shift) * self._brick_strides[axis]
                + (coordinate & (BRICK - 1)) * inner)

    def coordinates(self, index) -> list:
        """The integer ``(x, y, z)`` of storage index ``index`` (the inverse of
        :meth:`address`; bricked padding lanes lie beyond the grid)."""
        if self.bricks is None:
            nx, ny, _ = self.resolution
            return [index % nx, (index // nx) % ny, index // (nx * ny)]
        shift = BRICK.bit_length() - 1
        inner, brick = index & (BRICK**3 - 1), index >> (3 * shift)
        bx, by, _ = self.bricks
        blocks = [brick % bx, (brick // bx) % by, brick // (bx * by)]
        return [(b << shift) + ((inner >> (shift * a)) & (BRICK - 1))
                for a, b in enumerate(blocks)]

    @property
    def rows_share_words(self) -> bool:
        """Whether each 32-bit word holds several x-neighbours and every row's words start
        at the same x (bricks: 8 values a brick row, x fastest; linear rows whose length
        is a multiple of a word's values), so a lane along x crosses into its face rows'
        next words at the same step for all 4 of them (:mod:`~mi_opacorr.corner_cache`)."""
        if self.scalar or self.layout.bits == 32:
            return False
        return self.bricks is not None or self.resolution[0] % self.layout.per_word == 0

    def fetch(self, index) -> mi.Float:
        if self.scalar:
            return float(self.words[index])
        return fetch(self.words, self.layout, index)

    def histogram(self) -> tuple[np.ndarray, np.ndarray]:
        """A bricked grid's distinct values and their exact counts (computed when asked:
        about 9 s a GiB of 8-bit data, for the transfer-function presets' window)."""
        lanes = np.asarray(self.words).view(self.layout.lane_type)
        counts = brick_histogram(lanes, self.layout, self.resolution)
        present = np.flatnonzero(counts)
        return present + self.layout.offset, counts[present]

    def values(self) -> np.ndarray:
        """A linear grid's values ``[z, y, x]`` in their narrowest exact numpy type."""
        if self.bricks is not None:
            raise ValueError("a bricked grid has no linear values array (see histogram())")
        nx, ny, nz = self.resolution
        if self.scalar:
            return self.words.reshape(nz, ny, nx)
        return stored_values(np.asarray(self.words), self.layout,
                             nx * ny * nz).reshape(nz, ny, nx)


def row_values(words: Words, base, xs, held) -> list:
    """The values at x terms ``xs`` (increasing x, within 4 voxels) of the row starting
    at storage index ``base`` (a multiple of a word's values): the words of the voxels
    ``held`` cover them all; a held word past the first is read only in lanes where it
    is not the one before (a masked gather: along x, where no lane crosses into the next
    word, no load), and the others' values come from the word of the held voxel before
    or after them. The lane of each value from its x term alone, the same for every
    row (traced once)."""
    group = [x >> words.layout.word_shift for x in xs]  # each voxel's word along its row
    held_words = {}
    for i in held:
        index = word_index(words.layout, xs[i] + base)
        if not held_words:
            held_words[i] = dr.gather(mi.UInt32, words.words, index)
            continue
        last = max(held_words)
        new = group[i] != group[last]
        held_words[i] = dr.select(new, dr.gather(mi.UInt32, words.words, index, new),
                                  held_words[last])
    out = []
    for i, x in enumerate(xs):
        word = held_words.get(i)
        if word is None:  # in the word of the held voxel before it, or after it
            lo = max(j for j in held if j < i)
            hi = min(j for j in held if j > i)
            word = dr.select(group[i] == group[lo], held_words[lo], held_words[hi])
        out.append(lane_value(word, words.layout, x))
    return out


# --------------------------------------------------------------------------- the plugin's input


def plugin_properties(values: np.ndarray, to_world: np.ndarray) -> dict:
    """The ``opacorr_grid`` dictionary of ``values[z, y, x]`` placed by ``to_world``
    (the unit cube -> world, as for ``gridvolume``): 8/16-bit grids in bricks with their
    macro-cell ranges, others in linear float32 words. ``values`` is read in slabs and on LLVM
    the device reads the words where they were written: memory is the packed grid + a slab."""
    check_finite("opacorr_grid: volume", values)
    layout = layout_for(values)
    nz, ny, nx = values.shape
    out = {"type": GRID_PLUGIN, "bits": layout.bits, "offset": layout.offset,
           "nx": nx, "ny": ny, "nz": nz,
           "to_world": mi.ScalarTransform4f(np.asarray(to_world, np.float64).tolist())}
    if layout.bits == 32 or mi.variant().startswith("scalar"):
        host = values if not isinstance(values, np.memmap) else np.asarray(values)
        return {**out, "words": mi.UInt32(pack(host, layout)), "bricked": False}
    lane_count = int(np.prod(brick_counts((nx, ny, nz)))) * BRICK**3
    if lane_count // layout.per_word > MAX_WORDS:
        raise ValueError(f"opacorr_grid: a {nx}x{ny}x{nz} grid at {layout.bits} bits needs "
                         f"{lane_count // layout.per_word} words, more than one Dr.Jit array "
                         "holds (2^32): render it in slabs (mi-opacorr render --bricks K)")
    # filled by numpy in slabs; on LLVM the Dr.Jit array then wraps it without a copy
    host = np.empty(-(-lane_count // layout.per_word), np.uint32)
    lo, hi = pack_bricks(values, layout, host.view(layout.lane_type))
    words = mi.UInt32(host)
    return {**out, "words": words, "bricked": True,
            "range_low": mi.Float(lo.ravel().astype(np.float32)),
            "range_high": mi.Float(hi.ravel().astype(np.float32))}


def ranges_from(props_get, resolution) -> tuple[np.ndarray, np.ndarray]:
    """The macro-cell ranges handed over with bricked words (the inverse of the above)."""
    shape = tuple(-(-n // MACRO_CELL) for n in reversed(resolution))
    out = []
    for key in ("range_low", "range_high"):
        values = np.asarray(props_get(key), np.float64)
        if values.size != np.prod(shape):
            raise ValueError(f"opacorr_grid: {key} must hold one value per {MACRO_CELL}^3 "
                             f"macro cell ({int(np.prod(shape))}), got {values.size}")
        out.append(values.reshape(shape))
    return tuple(out)
