"""The plans of a render: how its rays are marched, chosen at load and per wavefront.

:func:`render_plan` specializes the integrator's base plan (:class:`mi_opacorr.march.Plan`)
to a tiled render's rays where that was measured to pay (the axis they run along, corner
reuse); :func:`install_empty_space` gives the base plan its empty-space clip and skips under
the transfer function; :func:`segment_table` builds ``preintegrated``'s table. Functions of
the ``opacorr`` integrator's state (its properties and grid), not methods: the class stays
the plugin's face.
"""

from __future__ import annotations

import copy

import drjit as dr
import mitsuba as mi
import numpy as np

from . import corner_cache, march, planner, trace_constants, transfer, wavefront
from .classification import PreintegrationTable, TransferTable
from .corrections import CORRECTIONS
from .empty_space import MacroGrid
from .grid import MACRO_CELL
from .lookup import FaceWords

#: Empty-space skipping is turned off where fewer macro cells than this are empty: its
#: per-step cell lookup would cost more than it saves (Marschner-Lobb has none).
MIN_EMPTY_FRACTION = 0.05

#: ... and where fewer than this fraction over N are: the lookup is paid once a unit step
#: (once a cell along an axis) and saves its N samples. At N = 1 (bench_skipping.csv, AMD
#: Zen 3, CT data along -z, every fraction measured with skipping forced on) 26 % and 17 %
#: empty cells ran at 0.97-0.99x, 42 % at 1.43x; at N = 2, 17 % at 0.90x, 26 % at 1.14x.
SKIP_BREAK_EVEN_AT_UNIT_SAMPLING = 0.30


#: From this share of empty macro cells up, skipping pays on every CPU measured
#: (bench_skipping: each CT under its window preset, 70-90 % empty, 3.06-6.60x faster on AMD
#: Zen 3); between MIN_EMPTY_FRACTION and it the break-even depends on the CPU, the view and
#: N (17-42 % empty along -z on Zen 3: 0.90-1.83x; earlier, 29 % at N = 2 even on the Intel
#: VM), so the planner measures there.
SKIP_ALWAYS_FRACTION = 0.5


def min_empty_fraction(oversampling: int) -> float:
    """The share of empty macro cells from which the built-in rule takes empty-space
    skipping (where the planner has not measured)."""
    return max(MIN_EMPTY_FRACTION, SKIP_BREAK_EVEN_AT_UNIT_SAMPLING / oversampling)


def skipping_pays(integrator, macro: MacroGrid) -> dict[str, bool]:
    """Where the march steps over empty cells, ``{view class: on}`` (the classes of
    ``planner.view_class``: rays along a grid axis, the others): never below
    MIN_EMPTY_FRACTION of empty cells, always from SKIP_ALWAYS_FRACTION; between, what the
    planner measured on this machine for each class (its cache), else the built-in rule
    until the first render measures (``plan.skip_open``; where the planner applies: a whole
    grid of at least ``planner.PLANNER_MIN_VOXELS``)."""
    fraction = macro.fraction
    if fraction < MIN_EMPTY_FRACTION or fraction >= SKIP_ALWAYS_FRACTION:
        return every_view(fraction >= SKIP_ALWAYS_FRACTION)
    rule = every_view(fraction >= min_empty_fraction(integrator.oversampling))
    grid = integrator.grid
    if grid.slab_depth is not None or grid.voxels < planner.PLANNER_MIN_VOXELS:
        return rule
    key = planner.skip_key(integrator._reads.key, integrator.correction, fraction)
    cached = planner.cached_skipping(key)
    if cached is None:
        integrator._plan.skip_open = key, macro
        return rule
    return cached


def every_view(on: bool) -> dict[str, bool]:
    """The same skipping choice for every view class."""
    return {planner.AXIS: on, planner.OBLIQUE: on}


def frame_skips(integrator, exact: int | None) -> bool:
    """Whether a frame whose rays run exactly along grid axis ``exact`` (None: not) skips:
    the base plan's skips, where its choice for the frame's view class is on."""
    base = integrator._plan
    view = planner.AXIS if exact is not None else planner.OBLIQUE
    return base.skip is not None and (base.skip_in is None or base.skip_in[view])


#: The oversampling from which shaded renders without gradient words reuse the last cell's
#: values and gradients in every view, not only near a grid axis (measured at N = 2 and 5).
OBLIQUE_SHADED_CELLS = 5


def render_plan(integrator, ray: mi.Ray3f) -> march.Plan:
    """The plan of a tiled render, specialized to its rays where that was measured to
    pay (bench_user_path --no-axis, --no-reuse): gray renders (shaded ones:
    :func:`shaded_plan`) the axis the rays run exactly along, if
    any (their other coordinates stay constant), and corner reuse
    (:mod:`~mi_opacorr.corner_cache`) for a packed grid: along x the face shift (a step
    to the next cell reads one face: one face word, or 4 values from words read once
    per word along x), along another axis at
    N >= 2 the last cell's corners, where a packet's lanes cross cells together and
    about (N - 1) / N of the samples lie in their predecessor's cell (elsewhere the
    lanes rarely skip a read together and the branch costs more than it saves)."""
    if integrator._shaded:
        return shaded_plan(integrator, ray)
    exact, near = integrator.grid.ray_axes(ray)
    along = exact if integrator._axis_specialized else None
    # a face is one face word, or 4 packed values (a benchmark's cell words have none)
    reads_faces = integrator.grid.corners is None or isinstance(integrator.grid.corners, FaceWords)
    reuse = None
    if integrator._corner_reuse and integrator.grid.compact:
        if exact == 0 and reads_faces:
            # the rows' words where no face words are (measured where they are too:
            # 0.95-1.15x of them at 256^3-512^3, +x, N = 1, 2, 5; in cache 0.86-1.00x)
            shares = (integrator._row_words and integrator.grid.corners is None
                      and integrator.grid.data().rows_share_words)
            reuse = corner_cache.WORD_FACES if shares else corner_cache.FACES
        elif integrator.oversampling >= 2 and near is not None:
            reuse = corner_cache.CELLS
    skips = frame_skips(integrator, exact)
    branch = branches_skips(integrator, near, skips)
    skip_axis, gated = skip_lookups(integrator, exact, near, skips)
    dropped = integrator._plan.skip is not None and not skips
    if (along is None and reuse is None and not branch and not gated and skip_axis is None
            and not dropped):
        return integrator._plan
    plan = copy.copy(integrator._plan)
    plan.along, plan.reuse, plan.branch_skips = along, reuse, branch
    plan.skip_axis, plan.gated_skips = skip_axis, gated
    if dropped:
        plan.skip = None
    return plan


def branches_skips(integrator, near: int | None, skips: bool) -> bool:
    """Whether the unrolled step reads its samples only where it does not skip
    (march.branched_voxel_step): where the primal skips and the rays run near a grid axis
    ``near``, so that a packet's lanes skip together (bench_skip_branch, AMD Zen 3, the CTs
    under their window presets, 512^2, N = 1, 2, 5: along -z and +x 0.97-1.17x as fast as
    the unrolled step, median 1.05x, with the skips looked up once a cell; obliquely, ad hoc
    on the foot and the engine, 0.93-1.04x). ``skips``: the frame skips (:func:`frame_skips`).
    Benchmarks turn it off (``_branch_skips``)."""
    return integrator._branch_skips and skips and near is not None


def skip_lookups(integrator, exact: int | None, near: int | None, skips: bool) -> tuple:
    """How the primal looks its skips up (march.skippable_steps): ``(skip_axis, gated)``.
    Rays running exactly along grid axis ``exact`` read the bits of their row of cells
    (``skip_axis``; the row words made here, before the trace); rays near axis ``near``
    look the cube up once a cell, inside a branch (``gated``: a packet's lanes leave their
    cells together); others every unit step. The cube's lookup is a gather (on AVX2 without
    fast gathers LLVM emits it lane by lane) and at N = 1 can cost more than the skips
    save; the rows' bits cost no gather a step (bench_skip_lookups compares the three).
    Benchmarks turn them off (``_row_skips``, ``_gated_skips``)."""
    base = integrator._plan
    if not skips:
        return None, False
    if integrator._row_skips and exact is not None and not base.skip.slab:
        base.skip.row_words(exact)
        return exact, False
    return None, integrator._gated_skips and near is not None


#: The oversampling from which a shaded render that reuses nothing from the last cell takes
#: a unit step's samples one at a time (march.sample_step) instead of unrolled: a loop body
#: of one sample's 10-32 reads and its lighting, not N of them (bench_sample_loop, AMD Zen
#: 3, 256^3 CTs and noise: obliquely at N = 3-5 1.1-1.8x faster; along -z and +y on the
#: grid as stored, without corner reuse, 1.4-1.6x; at N = 2 even or slower;
#: where the face shift is taken 0.7-1.1x, gray 0.6-0.8x: there the unrolled samples
#: share their reads' work).
SAMPLE_LOOP_MIN_OVERSAMPLING = 3


#: The oversampling from which a shaded render that reads gradient words keeps the last
#: cell's values and differences where its rays run near a grid axis without the face shift
#: (along y or z on the grid as stored: 512^3 and larger, whose re-stored copies do not fit
#: ``lookup_memory``): bench_sample_loop (AMD Zen 3, -z on the grid as stored) 0.44-0.89x
#: the bare march's time at N = 2-5 but for the engine at N = 2 (1.22x), and faster than
#: the sample loop at N = 3 and 5 but for the engine at N = 5 (even); at N = 1, ad hoc on
#: 256^3 noise, 1.27x the bare march's time (one sample a cell).
GRADIENT_WORD_CELLS = 2


def shaded_plan(integrator, ray: mi.Ray3f) -> march.Plan:
    """A shaded tiled render's plan: the face shift of values and gradients for rays
    exactly along x where each face is one face word and 4 gradient words (the ``grid``
    scheme from the packed grid's lookup tables: every lookup of a sample is its own;
    measured ad hoc at 256^3 and 512^3, N = 1, 2, 5: 1.30-2.34x along +-x); without
    the tables the last cell's values and gradients (:func:`shaded_cells`), with the
    gradient words too near another axis at N >= 2 (:data:`GRADIENT_WORD_CELLS`); where
    nothing is reused, at N >= 3, the samples in a loop of their own
    (:func:`takes_sample_loop`); else, skipping near an axis, the branched step
    (:func:`branches_skips`)."""
    reuse = None
    packed_words = (integrator._corner_reuse and integrator.grid.compact
                    and integrator.gradient == "grid" and not integrator.grid.float_table)
    exact, near = (integrator.grid.ray_axes(ray) if packed_words or integrator._plan.skip
                   is not None else (None, None))
    if packed_words:  # the grid scheme from the packed words
        if integrator._packed is None:  # no gradient words: 32 reads a sample
            reuse = corner_cache.SHADED_CELLS if shaded_cells(integrator, ray) else None
        elif isinstance(integrator.grid.corners, FaceWords) and exact == 0:
            reuse = corner_cache.SHADED_FACES
        elif near is not None and integrator.oversampling >= GRADIENT_WORD_CELLS:
            reuse = corner_cache.SHADED_CELLS
    sample_loop = takes_sample_loop(integrator, reuse)
    skips = frame_skips(integrator, exact)
    branch = not sample_loop and branches_skips(integrator, near, skips)  # the loop branches
    skip_axis, gated = skip_lookups(integrator, exact, near, skips)
    dropped = integrator._plan.skip is not None and not skips
    if (reuse is None and not sample_loop and not branch and not gated and skip_axis is None
            and not dropped):
        return integrator._plan
    plan = copy.copy(integrator._plan)
    plan.reuse, plan.sample_loop, plan.branch_skips = reuse, sample_loop, branch
    plan.skip_axis, plan.gated_skips = skip_axis, gated
    if dropped:
        plan.skip = None
    if sample_loop:  # made once (a frame's new array would make the frozen march re-walk)
        base = integrator._plan
        if base.sample_offsets is None:
            base.sample_offsets = march.sample_offsets(base)
        plan.sample_offsets = base.sample_offsets
    return plan


def takes_sample_loop(integrator, reuse: str | None) -> bool:
    """Whether a shaded render's unit steps take their samples one at a time: a per-sample
    correction (``none``, ``lacroute``), N >= SAMPLE_LOOP_MIN_OVERSAMPLING and nothing
    reused from the last cell (``reuse`` None). Benchmarks turn it off (``_sample_loop``)."""
    return (integrator._sample_loop and reuse is None
            and integrator._plan.correct_sample is not None
            and integrator.oversampling >= SAMPLE_LOOP_MIN_OVERSAMPLING)


def shaded_cells(integrator, ray: mi.Ray3f) -> bool:
    """Whether a shaded render whose lookups read 32 packed values a sample (the
    ``grid`` scheme without gradient words, e.g. 1024^3 under the default
    ``lookup_memory``) reuses the last cell's values and gradients: near a grid axis at
    N >= 2 and in any view at N >= 5 (bench_user_path_shaded_cells, 1024^3: along the
    axes faster at N = 2 and 5, obliquely a little faster at N = 5 and, in an earlier
    run, slower at N = 2, where a packet's lanes enter new cells apart)."""
    return integrator.oversampling >= OBLIQUE_SHADED_CELLS or (
        integrator.oversampling >= 2 and integrator.grid.ray_axes(ray)[1] is not None)


def uses_empty_space(integrator) -> bool:
    """Whether the march clips and skips by the empty macro cells: not for preintegrated
    segments, registered corrections or scalar variants (no gathers of the cell
    distances), and not where ``empty_space_skipping`` is off."""
    return (integrator.empty_space_skipping and not integrator._preintegrated
            and integrator.correction in CORRECTIONS and not integrator.grid.scalar)


def empty_share(integrator, ranges: tuple) -> float | None:
    """The share of macro cells (``ranges``) the transfer function leaves empty, where the
    march clips and skips by them and the function is a trace constant (``dynamic``: None,
    the function changes under one kernel): the read planner keys its plans by it."""
    if not uses_empty_space(integrator) or integrator.dynamic:
        return None
    lo, hi = ranges
    return float(np.mean(transfer.zero_opacity(integrator._tf, integrator.max_value, lo, hi)))


def install_empty_space(integrator, ranges: tuple, cell: int = MACRO_CELL) -> None:
    """Empty-space skipping under the current transfer function, where it is lossless
    (not for preintegrated segments, registered corrections or scalar variants, and not
    where ``empty_space_skipping`` is off): each ray marched only where its box meets
    the cells that are not empty (``plan.visible``), and the steps over cubes of empty
    macro cells (``plan.skip``) where that pays (:func:`skipping_pays`: the per-step lookup
    can cost more than it saves). ``dynamic``: the
    cells under the kernel's opacity table, both always on and the box a kernel input, so
    that a new transfer function is new cells for the same kernel. ``cell``: the cells'
    size, that of ``ranges`` (a benchmark's other than MACRO_CELL)."""
    integrator._plan.skip = integrator._plan.visible = integrator._plan.skip_open = None
    integrator._plan.skip_in = None
    if not uses_empty_space(integrator):
        return
    lo, hi = ranges  # per macro cell
    if integrator.dynamic:
        table, _ = trace_constants.dynamic_tables(integrator)
        empty = transfer.table_zero_opacity(table, *integrator._data_range, lo, hi)
    else:
        empty = transfer.zero_opacity(integrator._tf, integrator.max_value, lo, hi)
    # a slab of a bricked render: its cells sit at its first layer's cell of the whole
    macro = MacroGrid(empty, cell, z_origin=integrator.grid.z_origin // cell,
                      z_cells=-(-integrator.resolution[2] // cell),
                      resolution=integrator.resolution)
    if integrator.dynamic:
        integrator._plan.visible = kernel_input_box(macro.visible, integrator.resolution)
        integrator._plan.skip = macro
        return
    integrator._plan.visible = macro.visible
    skip_in = skipping_pays(integrator, macro)
    integrator._plan.skip_in = skip_in
    if any(skip_in.values()):
        integrator._plan.skip = macro


def settle_skipping(integrator, march, views: tuple) -> None:
    """Where :func:`skipping_pays` left the choice open: the planner times the render's own
    ``march`` with and without the skips (along the calibration ``views``; once on this
    machine: cached), keeps the faster and says so in the render log; the twins' cells
    follow."""
    if integrator._plan.skip_open is None:
        return
    key, macro = integrator._plan.skip_open
    integrator._plan.skip_open = None

    def toggle(on: bool) -> None:
        integrator._plan.skip = macro if on else None

    integrator._plan.skip_in = None  # the calibration's skips in every view
    choice = planner.plan_skipping(integrator.grid, key, toggle, march, views=views)
    integrator._plan.skip_in = choice["skipping"]
    toggle(any(choice["skipping"].values()))
    integrator._reads.choice = {**integrator._reads.choice, "skipping": choice}
    mi.Log(mi.LogLevel.Info, "opacorr: " + planner.describe_skipping(choice))
    integrator._axis_views.transfer_changed(integrator)


def kernel_input_box(box: tuple | None, resolution: tuple) -> tuple:
    """A visible box as kernel inputs (opaque floats; None: the grid's whole box), so that
    the kernel does not change with it."""
    if box is None:
        box = (-0.5,) * 3, tuple(n - 0.5 for n in resolution)
    return tuple(tuple(dr.opaque(mi.Float, v) for v in corner) for corner in box)


def segment_table(integrator):
    """``preintegrated``: Eq 7's analytic table, or the table through the transfer
    function over its domain (its points' data values, and [0, M] where Eq 7 fills in)."""
    if integrator._tf.empty:
        return PreintegrationTable(integrator.oversampling, integrator.preintegration_resolution)
    tf = integrator._tf
    xs = [x for rows in (tf.opacity, tf.color) if rows for x, *_ in rows]
    if tf.opacity is None or tf.color is None:  # Eq 7 varies over [0, M]
        xs += [0.0, integrator.max_value]
    low, high = min(xs), max(xs)
    high = high if high > low else low + 1.0

    def classify(s):  # over the table's normalized domain
        return transfer.evaluate(tf, low + s * (high - low), integrator.max_value)

    return TransferTable(classify, (low, high), integrator.oversampling,
                         integrator.preintegration_resolution, gray=tf.color is None)


def renders_in_tiles(integrator, scene: mi.Scene, sensor: mi.Sensor, spp: int) -> bool:
    """Whether :meth:`render` marches in tiles: LLVM (where the order's cache benefit
    was measured), no scene around the volume (its integrator draws random numbers per
    lane), one wavefront (Mitsuba splits larger ones into passes) and no render
    properties Mitsuba's own render handles (``samples_per_pass``, ``timeout``)."""
    if not mi.variant().startswith("llvm") or integrator._mitsuba_render:
        return False
    if integrator._nested_for(scene) is not None:
        return False
    width, height = wavefront.film_pixels(sensor.film())
    spp = spp or sensor.sampler().sample_count()
    return width * height * spp < wavefront.MAX_WAVEFRONT
