"""Lossless lookup tables of a packed grid (8-bit; 16-bit: the face words of gray renders),
built on the device when a scene loads (the integrator's ``lookup_memory`` decides which
fit):

- *gradient words*: each voxel's three central differences of the ``grid`` gradient scheme,
  9 bits an axis in one 32-bit word (4 bytes a voxel); a shaded sample reads 8 values and 8
  difference words instead of 32 values;
- *face words* (the corner table): the 4 values of the cell face at fixed x that each voxel
  is the lower corner of, in one 32-bit word (4 bytes a voxel; 16-bit data: one 64-bit word,
  8 bytes); a trilinear lookup is two
  reads (its lower and upper x face, mostly in one cache line) instead of 8, and along x
  consecutive cells share a face (:mod:`~mi_opacorr.corner_cache`);
- *cell words* (a benchmark's alternative, bench_user_path ``--corner-tables``): the cell's
  8 corner values in one 64-bit word (8 bytes a voxel), one read a lookup: as many gather
  instructions a packet as the face words (a 64-bit gather moves 8 lanes, a 32-bit one
  16), half the gathered elements and twice the memory.

All are in the values' storage order (:class:`~mi_opacorr.storage.Words`) and give the
float32 path's values bit for bit.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .storage import Words

#: Bits of one axis's stored difference in a gradient word: an 8-bit grid's central
#: difference ``D[i+1] - D[i-1]`` lies in [-255, 255], stored biased (``+ 255``) in 9 bits,
#: three axes in 27 bits of one 32-bit word.
GRADIENT_BITS = 9
GRADIENT_BIAS = (1 << (GRADIENT_BITS - 1)) - 1  # 255
GRADIENT_WORD_BYTES = 4  # one word per stored voxel


def clamped_coordinates(words: Words) -> list:
    """The integer ``(x, y, z)`` of every stored element, clamped into the grid (the bricks'
    padding lanes, never read, take their nearest voxel's)."""
    coords = words.coordinates(dr.arange(mi.UInt32, words.lanes))
    return [dr.minimum(c, n - 1) for c, n in zip(coords, words.resolution, strict=True)]


def gradient_words(words: Words) -> mi.UInt32:
    """The ``grid`` gradient scheme's differences of an 8-bit grid, one word per stored
    voxel in the same order: axis ``a``'s ``D[hi] - D[lo]`` (``hi = i + 1``, ``lo = i - 1``
    inside, ``i`` itself at the border, as the table's) in bits ``9a .. 9a + 8``, biased by
    255. Lossless: decoded and divided by the span they cover, they are the table's float32
    values bit for bit. Built on the device (``4 x`` the 8-bit grid's bytes)."""
    coords = clamped_coordinates(words)
    out = mi.UInt32(0)
    for axis, (n, c) in enumerate(zip(words.resolution, coords, strict=True)):
        if n == 1:
            continue  # decoded as 0: no difference along an axis of one voxel
        base = sum(words.address(a, coords[a]) for a in range(3) if a != axis)
        hi = words.address(axis, dr.select(c < n - 1, c + 1, c))
        lo = words.address(axis, dr.select(c > 0, c - 1, c))
        difference = words.fetch(base + hi) - words.fetch(base + lo)  # exact: integers
        out |= mi.UInt32(mi.Int32(difference) + GRADIENT_BIAS) << (GRADIENT_BITS * axis)
    return written(out, words.lanes)


#: Default GiB an integrator may spend on the lookup tables of an 8-bit grid (on top of its
#: 1 byte a voxel): 512^3 takes them (shaded: gradient and face words, 1 GiB; gray: the face
#: or cell words, 0.5 or 1 GiB), 1024^3 none (shaded 8 GiB; gray 4 or 8 GiB), so a 1024^3
#: render keeps its 2 GiB gray / 4 GiB shaded target.
DEFAULT_LOOKUP_MEMORY_GIB = 2.0

#: The 8 corners of a cell, (ex, ey, ez) in {0, 1}^3, x fastest (a cell word's byte order).
CORNERS = [(ex, ey, ez) for ez in (0, 1) for ey in (0, 1) for ex in (0, 1)]


class CellWords:
    """One 64-bit word per stored voxel holding the 8 values of the cell whose lower corner
    it is (byte ``k``: corner ``k`` of :data:`CORNERS`; clamped at the far faces, as the
    lookups are): one read a lookup. Built on the device, in the values' storage order."""

    #: Bytes a stored voxel takes: its cell's 8 corner values, 8 bits each.
    BYTES = 8

    def __init__(self, words: Words) -> None:
        if words.layout.bits != 8:
            raise ValueError(f"cell words hold 8-bit values, got {words.layout.bits}-bit data")
        terms = far_terms(words)
        out = mi.UInt64(0)
        for k, (ex, ey, ez) in enumerate(CORNERS):
            stored = stored_value(words, terms[0][ex] + terms[1][ey] + terms[2][ez])
            out |= mi.UInt64(stored) << (8 * k)
        self.table = written(out, words.lanes)

    def reads(self, terms) -> list:
        """The raw words a lookup reads (``terms``: :meth:`Grid.corner_terms`' per axis)."""
        return [dr.gather(mi.UInt64, self.table, terms[0][0] + terms[1][0] + terms[2][0])]

    def corners(self, words: Words, terms) -> list:
        """The cell's 8 corner values (:data:`CORNERS` order) from its one word."""
        (word,) = self.reads(terms)
        return offset_values(words, [mi.UInt32((word >> (8 * k)) & 0xFF) for k in range(8)])


class FaceWords:
    """One word per stored voxel holding the 4 values ``(x, y + ey, z + ez)`` of the cell
    face whose lower corner it is (field ``ey + 2 ez``; clamped at the far faces): 32 bits
    for 8-bit data, 64 for 16-bit data. A lookup reads the faces at ``x0`` and ``x0 + 1``,
    which lie side by side in a brick row (one cache line but at a brick's last column).
    8-bit: half the cell words' bytes and traffic, the same gather instructions a packet,
    16 lanes to a gather; 16-bit: 8 lanes to a gather, 4 instructions a lookup instead of
    the packed words' 8."""

    #: Bytes a stored voxel takes at 8 bits: its face's 4 corner values (16-bit: twice).
    BYTES = 4

    @classmethod
    def bytes_for(cls, words: Words) -> int:
        """Bytes a stored voxel of ``words`` takes."""
        return cls.BYTES * words.layout.bits // 8

    def __init__(self, words: Words) -> None:
        self.bits = words.layout.bits  # a field's bits: the data's
        self.word_type = mi.UInt32 if self.bits == 8 else mi.UInt64
        x, y, z = far_terms(words)
        out = self.word_type(0)
        for ez in (0, 1):
            for ey in (0, 1):
                value = self.word_type(stored_value(words, x[0] + y[ey] + z[ez]))
                out |= value << (self.bits * (ey + 2 * ez))
        self.table = written(out, words.lanes)

    def reads(self, terms) -> list:
        """The lower and upper x faces' words (``terms``: as :meth:`CellWords.reads`)."""
        return [self.read(terms, ex) for ex in (0, 1)]

    def read(self, terms, ex: int):
        """The word of the cell's lower (``ex`` 0) or upper (1) x face."""
        return dr.gather(self.word_type, self.table, terms[0][ex] + terms[1][0] + terms[2][0])

    def corners(self, words: Words, terms) -> list:
        """The cell's 8 corner values (:data:`CORNERS` order) from its two face words."""
        faces = self.reads(terms)
        return offset_values(words, [self._field(faces[ex], ey + 2 * ez)
                                     for ex, ey, ez in CORNERS])

    def decode_face(self, words: Words, face) -> list:
        """A face word's 4 values, ``(y + ey, z + ez)`` at ``ey + 2 ez``."""
        return offset_values(words, [self._field(face, k) for k in range(4)])

    def _field(self, face, k: int) -> mi.UInt32:
        return mi.UInt32((face >> (self.bits * k)) & ((1 << self.bits) - 1))


def far_terms(words: Words) -> list:
    """Per axis, the storage-index terms of every stored element's coordinate and the next
    one (clamped into the grid): the corners a corner table holds."""
    return [(words.address(axis, c), words.address(axis, dr.minimum(c + 1, n - 1)))
            for axis, (n, c) in enumerate(zip(words.resolution, clamped_coordinates(words),
                                              strict=True))]


def stored_value(words: Words, index) -> mi.UInt32:
    """The stored integer (value minus the layout's offset) of element ``index``."""
    return mi.UInt32(words.fetch(index) - words.layout.offset)


def offset_values(words: Words, stored: list) -> list:
    """Stored integers as the values they stand for."""
    values = [mi.Float(v) for v in stored]
    offset = words.layout.offset
    return [v + offset for v in values] if offset else values


def written(value, lanes: int):
    """``value`` (one entry a stored voxel) evaluated into memory by a scatter: Dr.Jit
    streams a kernel's outputs with non-temporal stores, which beside gathers run many times
    slower on some CPUs (scripts/bench_develop.py); the same words either way."""
    out = dr.zeros(type(value), lanes)
    dr.scatter(out, value, dr.arange(mi.UInt32, lanes))
    dr.eval(out)
    return out


def lookup_tables(words: Words, budget_gib: float, shaded: bool,
                  corner_table: type | None = None, in_cache_bytes: int = 0) -> tuple:
    """``(corners, gradients)``: the lossless lookup tables of an 8-bit grid that fit
    ``budget_gib`` together, None for each that does not (or for other grids; 16-bit grids:
    the 16-bit face words of gray renders within ``in_cache_bytes``, where they were
    measured as fast as the packed words along +x and faster in the other views, and not
    beyond, where they were slower in some (both in bench_user_path_16bit_faces); 16-bit
    differences would take 8 bytes a voxel: not built, shaded lookups read the packed
    words by rows). Shaded
    renders take the gradient words first (32 reads a sample become 16), then the corner
    table (16 reads become 10); gray ones only the corner table (8 reads become 2).
    ``corner_table``: :class:`FaceWords` (None), or :class:`CellWords` for a benchmark; the
    face words were measured as fast or faster in every view and N, gray and shaded, at
    half the memory (bench_user_path ``--corner-tables``, docs/benchmarks.md)."""
    corner_table = corner_table or FaceWords
    wants_corners, wants_gradients = tables_that_fit(words, budget_gib, shaded, corner_table,
                                                     in_cache_bytes)
    gradients = gradient_words(words) if wants_gradients else None
    corners = corner_table(words) if wants_corners else None
    return corners, gradients


def tables_that_fit(words: Words, budget_gib: float, shaded: bool,
                    corner_table: type | None = None, in_cache_bytes: int = 0
                    ) -> tuple[bool, bool]:
    """``(corners, gradients)``: which of :func:`lookup_tables`' tables it builds (without
    building them)."""
    corner_table = corner_table or FaceWords
    if words.scalar or words.wide:  # (wide: tables of more than 2^32 entries)
        return False, False
    if words.layout.bits == 16:  # gray in cache only: the 16-bit face words
        size = FaceWords.bytes_for(words) * words.lanes
        return not shaded and size <= min(budget_gib * 2**30, in_cache_bytes), False
    if words.layout.bits != 8:
        return False, False
    lanes = words.lanes
    left = budget_gib * 2**30
    gradients = shaded and GRADIENT_WORD_BYTES * lanes <= left
    if gradients:
        left -= GRADIENT_WORD_BYTES * lanes
    return corner_table.BYTES * lanes <= left, gradients


def decode_difference(word, axis: int) -> mi.Float:
    """Axis ``axis``'s difference from a gradient word (:func:`gradient_words`)."""
    field = (word >> (GRADIENT_BITS * axis)) & ((1 << GRADIENT_BITS) - 1)
    return mi.Float(mi.Int32(field) - GRADIENT_BIAS)
