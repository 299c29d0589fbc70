"""The march's corner reuse: loop state that lets a lookup take what its lane's previous
sample read instead of reading it again (the tiled render's specializations to its rays,
:func:`mi_opacorr.plans.render_plan`).

- :class:`CellCache` (rays near a grid axis, N >= 2): the lower corner and the 8 corner values
  of the last cell; a sample in the same cell takes them (about (N - 1) / N of the samples).
  Shaded renders without gradient words (32 values a sample) keep the 8 corners' values and
  differences the same way, in every view.
- :class:`FaceCache` (rays exactly along x): the lower corner's x and the values (shaded:
  values and gradients) on the two x faces (:class:`~mi_opacorr.lookup.FaceWords`) of the
  last cell at the lane's fixed ``(fy, fz)``; the same cell takes both, the next cell along
  +x takes the last upper face as its lower one (along -x the last lower face as its upper
  one), so a step to a new cell reads and interpolates one face, not two. Over packed words
  (no face words: e.g. 1024^3, 16-bit data) the face's 4 values are 4 words that also hold
  their x-neighbours (:attr:`~mi_opacorr.storage.Words.rows_share_words`): :class:`RowWords`
  keeps them, so a lane reads them once per word (4 cells along x at 8 bits, 2 at 16).

The reads sit in symbolic ifs (``dr.if_stmt``), which Dr.Jit's LLVM backend skips for a
packet where no lane needs them. The cell cache gives the same corner values, so the same
image bit for bit; the face cache interpolates in y and z before x, a few float roundings
from the trilinear lookup's order (the difference is bounded in tests/test_corner_reuse.py).
Dataclasses: Dr.Jit carries them as loop state.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import drjit as dr
import mitsuba as mi

#: Corner values a :class:`CellCache` holds: the 8 of a cell.
CELL_CORNERS = 8

#: The kinds of reuse a render plan can take (:func:`empty`): the last cell's corners, the
#: face shift of a value, and of a value and its gradient (shaded, the ``grid`` scheme).
CELLS = "cells"
FACES = "faces"
WORD_FACES = "word_faces"
SHADED_FACES = "shaded_faces"
SHADED_CELLS = "shaded_cells"

#: A word index no grid has (a Dr.Jit array holds at most 2^32 - 1 words).
NO_WORD = 2**32 - 1


@dataclasses.dataclass
class CellCache:
    """The lower corner ``(x0, y0, z0)`` (floats) of the last cell a lane read and its
    corner values."""

    key: list
    values: list


@dataclasses.dataclass
class RowWords:
    """The packed words a lane read last for a face's 4 rows ``(y + ey, z + ez)``, and the
    index of the first one (the key: the others follow it along x)."""

    key: mi.UInt32
    words: list


@dataclasses.dataclass
class FaceCache:
    """The lower corner's ``x0`` of the last cell a lane read (its ``y0, z0`` and the
    fractions ``fy, fz`` do not change along x), the values on its lower and upper x
    faces and, over packed words, their rows' words (None: face words)."""

    x0: mi.Float
    faces: list
    rows: RowWords | None = None


def empty(kind: str | None):
    """The loop state before a ray's first sample: no lane has read a cell (None: no
    reuse). Grid coordinates are >= 0, so the keys below match no cell."""
    if kind is None:
        return None
    if kind == FACES:
        return FaceCache(mi.Float(-2.0), [mi.Float(0.0)] * 2)
    if kind == WORD_FACES:
        return FaceCache(mi.Float(-2.0), [mi.Float(0.0)] * 2,
                         RowWords(mi.UInt32(NO_WORD), [mi.UInt32(0)] * 4))
    if kind == SHADED_FACES:  # [D, dD/dx, dD/dy, dD/dz] on each face
        return FaceCache(mi.Float(-2.0), [mi.Vector4f(0.0)] * 2)
    if kind == SHADED_CELLS:  # the 8 corners' D and 3 differences
        return CellCache([mi.Float(-1.0)] * 3, [mi.Float(0.0)] * (4 * CELL_CORNERS))
    return CellCache([mi.Float(-1.0)] * 3, [mi.Float(0.0)] * CELL_CORNERS)


def cached_corners(cache: CellCache, lower: list, fetch: Callable) -> tuple[list, CellCache]:
    """``(fetch(lower), cache)``: the corner values of the cell with lower corner ``lower``,
    read where it differs from the lane's last cell, else that one's."""
    changed = (lower[0] != cache.key[0]) | (lower[1] != cache.key[1]) | \
        (lower[2] != cache.key[2])
    values = dr.if_stmt((lower, cache.values), changed, lambda lo, c: fetch(lo),
                        lambda lo, c: list(c), label="opacorr_reuse")
    return values, CellCache(lower, values)


def shifted_faces(cache: FaceCache, x0, read: Callable) -> tuple[list, FaceCache]:
    """``([lower, upper], cache)``: the face values of the cell at ``x0`` for a ray along
    x, each read only where the lane's last cell does not hold it: ``read(ex, rows)`` reads
    the lower (``ex`` 0) or upper face and returns it with the rows' words it now holds."""
    last_lower, last_upper = cache.faces
    same = x0 == cache.x0
    up = x0 == cache.x0 + 1.0  # the last upper face is this lower one
    down = x0 == cache.x0 - 1.0  # the last lower face is this upper one
    lower, rows = dr.if_stmt(
        (last_lower, last_upper, cache.rows), ~(same | up), lambda lo, hi, rows: read(0, rows),
        lambda lo, hi, rows: (dr.select(same, lo, hi), rows), label="opacorr_lower_face")
    upper, rows = dr.if_stmt(
        (last_lower, last_upper, rows), ~(same | down), lambda lo, hi, rows: read(1, rows),
        lambda lo, hi, rows: (dr.select(same, hi, lo), rows), label="opacorr_upper_face")
    return [lower, upper], FaceCache(x0, [lower, upper], rows)


def held_words(rows: RowWords, key, read: Callable) -> tuple[list, RowWords]:
    """``(words, rows)``: the words ``read()`` reads, whose first is word ``key``, read only
    where the lane's last words are others."""
    words = dr.if_stmt((rows.words,), key != rows.key, lambda held: read(),
                       lambda held: list(held), label="opacorr_face_rows")
    return words, RowWords(key, words)
