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

if sys.byteorder != "little":  # the packed words are read as little-endian bytes
    raise ImportError("mi_opacorr.storage: packed grids need a little-endian machine")


@dataclass(frozen=True)
class Layout:
    """How one voxel is stored: ``bits`` per value and the ``offset`` added when read
    (``value = stored + offset``; float32 bits when ``bits == 32``)."""

    bits: int
    offset: float = 0.0

    @property
    def per_word(self) -> int:
        return 32 // self.bits


def layout_for(values: np.ndarray) -> Layout:
    """The smallest lossless layout of ``values``: 8 or 16 bits for integers (or integral
    floats) spanning fewer than 2^8 or 2^16 values, float32 otherwise."""
    values = np.asarray(values)
    if values.dtype.kind not in "uifb" or values.size == 0:
        raise ValueError(f"grid values must be numbers, got dtype {values.dtype}")
    low, high = float(values.min()), float(values.max())
    if values.dtype.kind == "f" and not _integral(values):
        return Layout(32)
    for bits in (8, 16):
        if low >= 0.0 and high < 2**bits:
            return Layout(bits)
        if high - low < 2**bits:  # e.g. signed CT values: stored above their minimum
            return Layout(bits, low)
    return Layout(32)


def _integral(values: np.ndarray) -> bool:
    """Every value finite, a whole number and below 2^24 (so float32 holds it exactly)."""
    flat = values.reshape(-1)
    for start in range(0, flat.size, CHUNK_VOXELS):
        part = flat[start:start + CHUNK_VOXELS]
        if not (np.all(np.isfinite(part)) and np.all(np.abs(part) < 2**24)
                and np.all(part == np.round(part))):
            return False
    return True


def pack(values: np.ndarray, layout: Layout) -> np.ndarray:
    """``values`` (any shape, flattened in C order) as little-endian ``uint32`` words."""
    flat = np.asarray(values).reshape(-1)
    if layout.bits == 32:
        return np.ascontiguousarray(flat, np.float32).view(np.uint32)
    per_word = layout.per_word
    words = np.zeros(-(-flat.size // per_word), np.uint32)
    lanes = words.view(np.uint8 if layout.bits == 8 else np.uint16)
    for start in range(0, flat.size, CHUNK_VOXELS):  # no full-size temporary
        part = flat[start:start + CHUNK_VOXELS]
        lanes[start:start + part.size] = part - layout.offset if layout.offset else part
    return words


def unpack(words: np.ndarray, layout: Layout, count: int) -> np.ndarray:
    """The stored values as they are read back, float64 (the float64 twin of :func:`fetch`)."""
    words = np.asarray(words, np.uint32)
    if layout.bits == 32:
        return words[:count].view(np.float32).astype(np.float64)
    lanes = words.view(np.uint8 if layout.bits == 8 else np.uint16)[:count]
    return lanes.astype(np.float64) + layout.offset


def stored_values(words: np.ndarray, layout: Layout, count: int) -> np.ndarray:
    """The values in their narrowest exact numpy type (a view of ``words`` where the offset
    is 0): what histograms and macro cells read without a float copy of the grid."""
    if layout.bits == 32:
        return words[:count].view(np.float32)
    lanes = words.view(np.uint8 if layout.bits == 8 else np.uint16)[:count]
    return lanes if layout.offset == 0.0 else lanes.astype(np.int32) + int(layout.offset)


def fetch(words, layout: Layout, index) -> mi.Float:
    """The value of voxel ``index`` (flat) from the device words: one 32-bit gather, then a
    shift and a mask (8/16 bits) or a bit cast (float32); the offset added where nonzero."""
    if layout.bits == 32:
        return dr.reinterpret_array(mi.Float, dr.gather(mi.UInt32, words, index))
    lane_bits = layout.bits.bit_length() - 1  # log2(bits): 3 or 4
    lane_shift = 2 if layout.bits == 8 else 1  # log2(values per word)
    word = dr.gather(mi.UInt32, words, index >> lane_shift)
    shift = (index & (layout.per_word - 1)) << lane_bits
    value = mi.Float((word >> shift) & ((1 << layout.bits) - 1))
    return value + layout.offset if layout.offset else value


class Words:
    """A grid's device words and their layout: the table the trilinear lookups read."""

    def __init__(self, words: np.ndarray, layout: Layout, count: int) -> None:
        if layout.bits not in STORAGE_BITS:
            raise ValueError(f"storage bits must be one of {STORAGE_BITS}, got {layout.bits}")
        need = -(-count // layout.per_word)
        if np.size(words) < need:
            raise ValueError(f"{count} voxels at {layout.bits} bits need {need} words, "
                             f"got {np.size(words)}")
        self.layout = layout
        self.count = count
        self.scalar = mi.variant().startswith("scalar")
        if self.scalar:  # scalar variants read plain floats
            self.words = unpack(np.asarray(words), layout, count).astype(np.float32)
        else:
            self.words = words if isinstance(words, mi.UInt32) else mi.UInt32(words)
            dr.eval(self.words)

    @property
    def nbytes(self) -> int:
        return 4 * dr.width(self.words) if not self.scalar else 4 * self.count

    def fetch(self, index) -> mi.Float:
        if self.scalar:
            return float(self.words[index])
        return fetch(self.words, self.layout, index)

    def values(self) -> np.ndarray:
        """The values, flat, in their narrowest exact numpy type (no copy where possible)."""
        if self.scalar:
            return self.words
        return stored_values(np.asarray(self.words), self.layout, self.count)


def plugin_properties(values: np.ndarray, to_world: np.ndarray) -> dict:
    """The ``opacorr_grid`` dictionary of ``values[z, y, x]`` placed by ``to_world``
    (the unit cube -> world, as for ``gridvolume``): the path of ``Volume.plugin_dict``."""
    layout = layout_for(values)
    _check_finite("volume", values, layout)
    nz, ny, nx = values.shape
    return {"type": GRID_PLUGIN, "words": mi.UInt32(pack(values, layout)),
            "bits": layout.bits, "offset": layout.offset, "nx": nx, "ny": ny, "nz": nz,
            "to_world": mi.ScalarTransform4f(np.asarray(to_world, np.float64).tolist())}


def _check_finite(where: str, values: np.ndarray, layout: Layout) -> None:
    if layout.bits == 32 and values.dtype.kind == "f":
        flat = values.reshape(-1)
        for start in range(0, flat.size, CHUNK_VOXELS):
            bad = ~np.isfinite(flat[start:start + CHUNK_VOXELS])
            if bad.any():
                z, y, x = np.unravel_index(start + int(np.argmax(bad)), values.shape)
                raise ValueError(f"opacorr_grid: {where} holds NaN/Inf values (first at "
                                 f"z={z}, y={y}, x={x}); the data must be finite")
