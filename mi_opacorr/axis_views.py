"""The grid re-stored along the rays: orthographic views along y or z march as fast as along x.

The march's face shift (:mod:`~mi_opacorr.corner_cache`) works along x only, the axis a
brick's rows run along in memory: a step to the next cell reads one face (one face word, or
4 values from words read once per 4 cells at 8 bits). Rays along y or z read whole cells
instead, and on an AMD EPYC (Zen 3 and Zen 4) a frame along -z took 1.6-2.4x as long as the
same frame along +x (bench_user_path_amd*.csv). Such a render marches a *twin*: the same bricks
with the rays' axis turned to x (a cyclic permutation of the axes, so every voxel stays where
it is in the world), read the way the planner chose for the grid (where the twin's words and
tables fit ``lookup_memory`` beside the grid's own tables; else no twin) and with its own
empty-space cells. The twin is built on the first render that runs along its axis and kept
until the data change; a new transfer function only remakes its empty-space cells.

Images equal the plain render's to float rounding: the trilinear lerps are taken in another
axis order (tests/test_axis_views.py). Only packed 8/16-bit grids (bricks) in JIT variants,
a whole grid (not a bricked render's slab), without self-shadows (their light volumes sit in
the grid's own frame).
"""

from __future__ import annotations

import contextlib
import copy
from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from . import plans, ray_axes, read_strategies
from .grid import Grid
from .storage import BRICK, Words, brick_counts

#: The axis order of a twin whose x is the rays' ``axis``: twin axis ``i`` is the grid's
#: axis ``PERMUTATIONS[axis][i]`` (cyclic: the twin keeps the grid's handedness).
PERMUTATIONS = {1: (1, 2, 0), 2: (2, 0, 1)}


def permuted_bricks(lanes: np.ndarray, resolution: tuple[int, int, int],
                    perm: tuple[int, int, int]) -> np.ndarray:
    """Bricked lanes (``x`` fastest in a brick and across bricks) of the grid whose axis
    ``i`` is this grid's axis ``perm[i]``: the same bricks, padding included, turned."""
    bx, by, bz = brick_counts(resolution)
    bricks = lanes[:bx * by * bz * BRICK**3].reshape(bz, by, bx, BRICK, BRICK, BRICK)
    # numpy's dimension of grid axis a: 2 - a among the bricks, 5 - a within one
    order = [2 - perm[2], 2 - perm[1], 2 - perm[0], 5 - perm[2], 5 - perm[1], 5 - perm[0]]
    return np.ascontiguousarray(bricks.transpose(order)).ravel()


def permuted_ranges(ranges: tuple, perm: tuple[int, int, int]) -> tuple:
    """Per-brick ``(lo, hi)`` arrays ``[cz, cy, cx]`` of the turned grid."""
    order = [2 - perm[2], 2 - perm[1], 2 - perm[0]]
    return tuple(np.ascontiguousarray(r.transpose(order)) for r in ranges)


def permuted_to_world(to_world: np.ndarray, perm: tuple[int, int, int]) -> np.ndarray:
    """``to_world`` of the turned grid: its unit-cube coordinate ``i`` is this grid's
    ``perm[i]``, so every voxel keeps its world position."""
    P = np.eye(4)
    P[:3, :3] = np.eye(3)[list(perm)]  # local' = P local
    return np.asarray(to_world, np.float64) @ P.T


@dataclass
class TwinVolume:
    """What :class:`~mi_opacorr.grid.Grid` reads of an ``opacorr_grid``: its words and
    placement."""

    words: Words
    to_world: np.ndarray
    is_opacorr_grid: bool = True
    z_origin: int = 0


def twin_grid(grid: Grid, axis: int) -> Grid:
    """``grid`` re-stored with ``axis`` as its x (:func:`permuted_bricks`)."""
    perm = PERMUTATIONS[axis]
    words = grid.data()
    lanes = np.asarray(words.words).view(words.layout.lane_type)
    turned = permuted_bricks(lanes, grid.resolution, perm).view(np.uint32)
    resolution = tuple(grid.resolution[a] for a in perm)
    twin_words = Words(mi.UInt32(turned), words.layout, resolution, True,
                       permuted_ranges(words.ranges, perm))
    return Grid(TwinVolume(twin_words, permuted_to_world(grid.volume.to_world, perm)),
                resolution)


def applies(integrator) -> bool:
    """Whether the integrator's renders may march a twin (see the module's notes)."""
    grid = integrator.grid
    return (grid.compact and not grid.scalar and grid.slab_depth is None
            and grid.data().bricks is not None and not grid.data().wide
            and integrator.self_shadows == "off" and integrator._axis_twins)


class View:
    """A twin and what the render reads it with: its grid, reads, plan and resolution."""

    def __init__(self, integrator, axis: int, strategy: read_strategies.ReadStrategy) -> None:
        self.grid = twin_grid(integrator.grid, axis)
        self.resolution = self.grid.resolution
        self.reads = copy.copy(integrator._reads)
        self.reads.grid = self.grid
        self.reads.install(strategy)
        self.reads.choice = {**integrator._reads.choice, "along": "xyz"[axis]}
        self.plan = copy.copy(integrator._plan)
        self.plan.grid = self.grid
        self.transfer_changed(integrator)

    def transfer_changed(self, integrator) -> None:
        """The twin's empty-space cells and segment table under the integrator's transfer
        function."""
        self.plan.table = integrator._plan.table
        with self.swapped_into(integrator):
            plans.install_empty_space(integrator, self.grid.macro_ranges())

    @contextlib.contextmanager
    def swapped_into(self, integrator):
        names = ("grid", "resolution", "_reads", "_plan")
        saved = [getattr(integrator, name) for name in names]
        for name, value in zip(names, (self.grid, self.resolution, self.reads, self.plan),
                               strict=True):
            setattr(integrator, name, value)
        try:
            yield
        finally:
            for name, value in zip(names, saved, strict=True):
                setattr(integrator, name, value)


def twin_bytes(integrator) -> int:
    """Bytes a twin takes: the grid's words and the tables of its read strategy."""
    reads, grid = integrator._reads, integrator.grid
    return grid.data().nbytes + reads.strategy.table_bytes(grid, integrator._need)


def twin_strategy(integrator, held_bytes: int = 0) -> read_strategies.ReadStrategy | None:
    """The read strategy of a twin: the grid's own, where the twin's words and tables fit
    the lookup budget beside the grid's tables and the twins already made (``held_bytes``);
    else None (no twin: read another way, e.g. shaded 512^3 without its gradient words, a
    twin ran slower than the grid as stored)."""
    reads, grid, need = integrator._reads, integrator.grid, integrator._need
    tables = reads.strategy.table_bytes(grid, need)
    if tables + held_bytes + twin_bytes(integrator) <= need.budget_gib * 2**30:
        return reads.strategy
    return None


def make_view(integrator, axis: int, held_bytes: int = 0) -> View | None:
    """The twin of ``axis``, or None where it does not fit the budget beside the twins
    already made (``held_bytes``; a log line either way: the render log says how the grid
    is read)."""
    strategy = twin_strategy(integrator, held_bytes)
    need = integrator._need
    mib = twin_bytes(integrator) / 2**20
    name = "xyz"[axis]
    if strategy is None:
        held = f" and {held_bytes / 2**20:.0f} MiB of copies along other axes" \
            if held_bytes else ""
        mi.Log(mi.LogLevel.Info, f"opacorr: rays along {name} read the grid as stored: its "
               f"copy along them ({mib:.0f} MiB) does not fit lookup_memory "
               f"{need.budget_gib:g} GiB beside the grid's tables{held}")
        return None
    mi.Log(mi.LogLevel.Info, f"opacorr: rays along {name} march the grid re-stored along "
           f"them ({strategy.name}, {mib:.0f} MiB more)")
    return View(integrator, axis, strategy)


class AxisViews:
    """The integrator's twins, one per axis, made when a render first runs along it."""

    def __init__(self) -> None:
        self._views: dict[int, View | None] = {}

    def forget(self) -> None:
        """The data changed: every twin is stale."""
        self._views.clear()

    def transfer_changed(self, integrator) -> None:
        for view in self._views.values():
            if view is not None:
                view.transfer_changed(integrator)

    def along(self, integrator, ray: mi.Ray3f):
        """A context in which the integrator marches ``ray`` from the twin of the axis
        the rays run exactly along (y or z), or from its own grid."""
        view = None
        if applies(integrator):
            # the twins' answers with the grid's: one read back for the frame's plan
            twins = [view.grid for view in self._views.values() if view is not None]
            exact, _ = ray_axes.axes_of([integrator.grid, *twins], ray)[0]
            if exact in PERMUTATIONS:
                if exact not in self._views:
                    held = twin_bytes(integrator) * sum(v is not None
                                                        for v in self._views.values())
                    self._views[exact] = make_view(integrator, exact, held)
                view = self._views[exact]
        return contextlib.nullcontext() if view is None else view.swapped_into(integrator)
