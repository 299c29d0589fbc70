"""The ways a render reads its grid, as named, interchangeable strategies.

Every strategy gives the same values bit for bit (tests/test_read_strategies.py); they differ
in what they read and how much memory they take, and which is fastest depends on the CPU and
the volume's size (a table that wins on one CPU can lose on another). One interface:
:meth:`ReadStrategy.applies` says whether a strategy can serve a grid within the lookup
budget, :meth:`ReadStrategy.install` builds its tables and sets the grid to read through
them. :mod:`mi_opacorr.planner` times the applicable ones on the user's machine and picks
one; ``read_strategy = <name>`` forces one.

- ``values``: a float32 ``gridvolume``'s own array (shaded ``grid`` scheme: its float32
  ``[D, gradient]`` table, 16 bytes a voxel). The only strategy of a gridvolume.
- ``words``: an ``opacorr_grid``'s packed 8/16-bit words alone (no table: 1 or 2 bytes a
  voxel; a shaded sample reads the cell's rows, 24-32 reads).
- ``gradient_words``: 8-bit shaded ``grid`` scheme: each voxel's central differences in one
  32-bit word (+4 bytes a voxel; 16 reads a sample).
- ``face_words``: the cell faces' 4 values in one word (+4 bytes a voxel at 8 bits, 8 at 16;
  a trilinear lookup reads 2 words), with the gradient words where shaded and both fit.
- ``float_table``: a packed grid's shaded ``grid`` lookups through the float32 path's
  ``[D, gradient]`` table, where it stays in the caches (16 bytes a voxel).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr

from . import grid as grid_module
from .grid import Grid
from .lookup import FaceWords, gradient_words, lookup_tables, tables_that_fit

#: ``read_strategy``'s value that lets the planner choose.
AUTO = "auto"


@dataclass(frozen=True)
class Need:
    """What a render asks of the reads: shaded lookups of the ``grid`` scheme (they read
    differences), and the GiB its tables may take (``lookup_memory``)."""

    shaded_grid: bool
    budget_gib: float


class ReadStrategy:
    """A way to read the grid: :attr:`name`, :meth:`applies`, :meth:`install`."""

    name = ""
    summary = ""

    def applies(self, grid: Grid, need: Need) -> bool:
        raise NotImplementedError

    def install(self, grid: Grid, need: Need):
        """Set ``grid`` to read this way; returns the shaded ``grid`` scheme's second table
        (a float ``[D, gradient]`` table or gradient words) or None."""
        raise NotImplementedError

    def table_bytes(self, grid: Grid, need: Need) -> int:
        """Bytes of the tables :meth:`install` builds (beside the data)."""
        return 0


def _reset(grid: Grid) -> None:
    grid.corners, grid.float_table = None, False


class Values(ReadStrategy):
    name = "values"
    summary = "a gridvolume's float32 array (shaded grid scheme: its [D, gradient] table)"

    def applies(self, grid: Grid, need: Need) -> bool:
        return not grid.compact

    def install(self, grid: Grid, need: Need):
        _reset(grid)
        if not need.shaded_grid:
            return None
        if grid.scalar:
            return grid.pack_value_gradient(grid.values())
        with dr.suspend_grad():
            packed = grid.pack_value_gradient_jit(grid.data())
        dr.eval(packed)
        return packed

    def table_bytes(self, grid: Grid, need: Need) -> int:
        return 16 * grid.voxels if need.shaded_grid else 0


class Words(ReadStrategy):
    name = "words"
    summary = "the packed 8/16-bit words alone (no table)"

    def applies(self, grid: Grid, need: Need) -> bool:
        return grid.compact

    def install(self, grid: Grid, need: Need):
        _reset(grid)
        return None


class GradientWords(ReadStrategy):
    name = "gradient_words"
    summary = "8-bit shaded grid scheme: the words and each voxel's differences (+4 B/voxel)"

    def applies(self, grid: Grid, need: Need) -> bool:
        return (grid.compact and need.shaded_grid
                and tables_that_fit(grid.data(), need.budget_gib, True)[1])

    def install(self, grid: Grid, need: Need):
        _reset(grid)
        return gradient_words(grid.data())

    def table_bytes(self, grid: Grid, need: Need) -> int:
        return 4 * grid.data().lanes


class FaceWordTables(ReadStrategy):
    name = "face_words"
    summary = "the cell faces' values in one word (+4 B/voxel at 8 bits), shaded with the " \
        "gradient words where both fit"

    def applies(self, grid: Grid, need: Need) -> bool:
        return grid.compact and self._fits(grid, need)[0]

    def install(self, grid: Grid, need: Need):
        _reset(grid)
        grid.corners, packed = lookup_tables(grid.data(), need.budget_gib, need.shaded_grid,
                                             in_cache_bytes=grid_module.IN_CACHE_TABLE_BYTES)
        return packed

    def table_bytes(self, grid: Grid, need: Need) -> int:
        corners, gradients = self._fits(grid, need)
        words = grid.data()
        return words.lanes * (FaceWords.bytes_for(words) * corners + 4 * gradients)

    @staticmethod
    def _fits(grid: Grid, need: Need) -> tuple[bool, bool]:
        return tables_that_fit(grid.data(), need.budget_gib, need.shaded_grid,
                               in_cache_bytes=grid_module.IN_CACHE_TABLE_BYTES)


class FloatTable(ReadStrategy):
    name = "float_table"
    summary = "packed grid, shaded grid scheme: the float32 [D, gradient] table, in cache"

    def applies(self, grid: Grid, need: Need) -> bool:
        return grid.compact and need.shaded_grid and grid.fits_float_table(need.budget_gib)

    def install(self, grid: Grid, need: Need):
        _reset(grid)
        with dr.suspend_grad():
            packed = grid.pack_value_gradient_jit(grid.unpacked())
        grid.float_table = True
        return packed

    def table_bytes(self, grid: Grid, need: Need) -> int:
        return 16 * grid.voxels


#: Every strategy, in the order taken where nothing is measured (the first that applies):
#: the choice measured on an Intel Xeon VM (docs/benchmarks.md).
STRATEGIES = (Values(), FloatTable(), FaceWordTables(), GradientWords(), Words())

BY_NAME = {s.name: s for s in STRATEGIES}

#: ``read_strategy``'s values.
NAMES = (AUTO, *BY_NAME)


def applicable(grid: Grid, need: Need) -> list[ReadStrategy]:
    """The strategies that can serve ``grid`` under ``need``, in :data:`STRATEGIES` order."""
    return [s for s in STRATEGIES if s.applies(grid, need)]


def default(grid: Grid, need: Need) -> ReadStrategy:
    """The strategy taken without a measurement: the first that applies."""
    return applicable(grid, need)[0]


def forced(name: str, grid: Grid, need: Need) -> ReadStrategy:
    """The strategy ``name`` (a user's ``read_strategy``), refused in one line where it
    cannot serve this grid."""
    strategy = BY_NAME[name]
    if not strategy.applies(grid, need):
        served = ", ".join(s.name for s in applicable(grid, need))
        raise ValueError(
            f"opacorr: parameter 'read_strategy': {name!r} cannot read this volume "
            f"({'a packed opacorr_grid' if grid.compact else 'a float32 gridvolume'}, "
            f"{'shaded grid scheme' if need.shaded_grid else 'no gradient table'}, "
            f"lookup_memory {need.budget_gib:g} GiB); use 'auto' or one of: {served}")
    return strategy
