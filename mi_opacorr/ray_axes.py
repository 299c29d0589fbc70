"""Which grid axis a frame's rays run along: one kernel and one read back a frame.

A tiled render's plan asks it of the grid (exactly along an axis: the other coordinates stay
constant; near one: a packet's lanes cross the cells' faces together) and, for views along y
or z, of the grid re-stored along the rays (:mod:`mi_opacorr.axis_views`), and each answer
reads a reduction back: a read back waits for the rays' kernel and launches its own, about
0.3-0.5 ms of a 10 ms frame (AMD Zen 3). Within :func:`frame` the answers for ``ray`` are
kept per grid, and :func:`axes_of` answers for several grids with one read back.
"""

from __future__ import annotations

import contextlib

import drjit as dr
import mitsuba as mi

#: Rays whose grid-space direction has at least this cosine with one grid axis count as
#: parallel to it: within 0.8 degrees, a 512-voxel ray drifts by at most 7 voxels across the
#: axis, so a packet's lanes still cross most cell faces together.
AXIS_PARALLEL_COS = 0.9999

#: The bits of one grid's failed tests (:func:`failed_tests`): 3 "not exactly", 3 "not near".
BITS_PER_GRID = 6

#: The frame's rays and their answers by grid (:func:`frame`; the grids outlive the frame).
_FRAME: dict = {"ray": None, "axes": {}}


@contextlib.contextmanager
def frame(ray: mi.Ray3f):
    """Within it, :func:`axes_of` answers once per grid for ``ray`` (the answers are let go
    with the rays at its end)."""
    outer = dict(_FRAME)
    _FRAME.update(ray=ray, axes={})
    try:
        yield
    finally:
        _FRAME.update(outer)


def failed_tests(grid, ray: mi.Ray3f) -> mi.UInt32:
    """Each ray's failed tests as bits: bit ``a``, a non-zero grid-space direction component
    ``a``; bit ``3 + a``, not within :data:`AXIS_PARALLEL_COS` of axis ``a``."""
    _, d = grid.ray_to_grid(ray)
    norm = dr.norm(d)
    failed = mi.UInt32(0)
    for axis, c in enumerate(d):
        failed |= dr.select(c == 0.0, 0, 1 << axis)
        failed |= dr.select(dr.abs(c) >= AXIS_PARALLEL_COS * norm, 0, 8 << axis)
    return failed


def axes_of_bits(bits: int) -> tuple[int | None, int | None]:
    """``(exact, near)`` from the rays' OR-reduced failed tests."""
    for axis in range(3):
        if all(not bits >> other & 1 for other in range(3) if other != axis):
            return axis, axis
    for axis in range(3):
        if not bits >> (3 + axis) & 1:
            return None, axis
    return None, None


def axes_of(grids: list, ray: mi.Ray3f) -> list[tuple[int | None, int | None]]:
    """``(exact, near)`` of ``ray`` in each grid (:meth:`mi_opacorr.grid.Grid.ray_axes`): the
    grid axis every ray runs exactly along (its other two direction components 0 in grid
    coordinates: an orthographic camera looking along it) and the one every ray runs near;
    None where there is none. The grids not answered yet in this frame in one reduction."""
    known = _FRAME["axes"] if _FRAME["ray"] is ray else {}  # outside a frame: thrown away
    asked = [grid for key, grid in {id(g): g for g in grids}.items() if key not in known]
    assert len(asked) * BITS_PER_GRID <= 32, "one UInt32 holds the tests of 5 grids"
    if asked:
        failed = mi.UInt32(0)
        for i, grid in enumerate(asked):
            failed |= failed_tests(grid, ray) << (BITS_PER_GRID * i)
        bits = int(dr.block_reduce(dr.ReduceOp.Or, failed, dr.width(failed))[0])
        known.update((id(grid), axes_of_bits(bits >> (BITS_PER_GRID * i)))
                     for i, grid in enumerate(asked))
    return [known[id(grid)] for grid in grids]
