"""The planner's measurement: the render's own march timed over a few thousand rays.

:func:`calibration_rays` makes orthographic rays along each of :data:`CALIBRATION_VIEWS`
(:data:`TWIN_CALIBRATION_VIEWS` where axis views march twins): about
:data:`CALIBRATION_TILES` (the skipping choice: :data:`SKIP_CALIBRATION_TILES`) of the tiled
render's tiles (32 x 32 rays in its 4 x 4 packets, at the pixel spacing of a
:data:`FRAME_PIXELS`-wide frame of the volume) on a lattice over the image. :func:`calibrate`
times each strategy's march (:func:`time_march`: tracing and compiling once, timed apart,
then the fastest of a few runs of its kernels) in :data:`CALIBRATION_ROUNDS` interleaved
rounds, keeping each strategy's fastest a view; the caches are evicted before each timed
run where the data and tables exceed the last-level cache many times (:class:`CacheFlush`),
and Dr.Jit's work blocks are sized so every core shares the rays (:func:`blocks_for`).
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import time
from collections.abc import Callable
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from . import cpu, wavefront
from .read_strategies import ReadStrategy

#: Grid-space directions of the calibration rays: along -z (the CLI's default view), along
#: +x (the axis views' specializations) and oblique (the CLI's ``30,20`` view: azimuth 30,
#: elevation 20 degrees; the general case).
CALIBRATION_VIEWS = ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0),
                     (-0.81379768, -0.46984631, -0.34202014))

#: The views where renders along y or z march the grid's twin turned to x
#: (:mod:`mi_opacorr.axis_views`): a -z frame's march is one along x of the twin, so its
#: calibration rays run along -x of the grid (measured on the tooth, shaded N = 5, AMD
#: Zen 3: timed along -z the planner found the float table and the face words even, while
#: the -z frames ran 1.65x faster with the face words' face shift).
TWIN_CALIBRATION_VIEWS = ((-1.0, 0.0, 0.0), *CALIBRATION_VIEWS[1:])


def calibration_views(twins: bool) -> tuple:
    """The calibration's ray directions: :data:`TWIN_CALIBRATION_VIEWS` where the renders
    march axis-view twins, else :data:`CALIBRATION_VIEWS`."""
    return TWIN_CALIBRATION_VIEWS if twins else CALIBRATION_VIEWS

#: Tiles a view, each one of the tiled render's (:data:`TILE` x :data:`TILE` rays, in its
#: :data:`PACKET` x :data:`PACKET` packets: 8192 rays), on a lattice over the image, at a
#: frame's pixel spacing: a tile's packets share bricks as a frame's do, and the image's
#: content is sampled over its whole extent. (Against full frames, AMD Zen 3, gray N = 1:
#: 128 scattered tiles of 8 x 8 rays at a pixel a voxel ranked the words ahead of the face
#: words on the lobster and 256^3 noise, whose frames run faster with the face words
#: (figures/bench_calibration_views_zen3*.csv at commit 9b5602b); these tiles rank them as
#: the frames do or within a few percent (the same figures today).)
CALIBRATION_TILES = 8

#: Tiles a view in the skipping choice's calibration (:func:`mi_opacorr.planner.plan_skipping`):
#: what skipping saves depends on the empty space along the rays, which a few tiles sample
#: poorly (AMD Zen 3, the rays' kernels alone, ad hoc: with 8 tiles the engine at N = 5 timed
#: the skips 0.87-0.95x the plain march along its axis views, frames 0.85-0.89x; the foot at
#: N = 1 obliquely 1.0x, frames 0.84x; with 32 tiles 0.82-0.89x and 0.64-0.69x).
SKIP_CALIBRATION_TILES = 32
TILE = wavefront.TILE_PIXELS
PACKET = wavefront.PACKET_PIXELS

#: The frame whose pixel spacing the calibration rays take: the volume's bounding sphere
#: over this many pixels, as the CLI's and the benchmarks' 512^2 orthographic frames.
FRAME_PIXELS = 512

#: Interleaved rounds of the candidates' timings (the second in the reverse order, so its
#: first candidate needs no new tables): a burst of load on a shared machine then slows one
#: round of a strategy, not all its runs, and each strategy keeps its fastest round a view.
CALIBRATION_ROUNDS = 2

#: Timed runs a strategy, view and round after the compiling one, the fastest counting: at
#: least :data:`MIN_REPEATS`, more (up to :data:`CALIBRATION_REPEATS`) while they add up to
#: less than :data:`MIN_TIMED_MS` (short runs are the noisiest on a shared machine; the
#: first run after a round's new tables is often the slowest, its pages cold).
CALIBRATION_REPEATS = 4
MIN_REPEATS = 2
MIN_TIMED_MS = 20.0

#: Working sets (data and tables) above this many last-level caches are timed from cold
#: caches (:class:`CacheFlush`); smaller ones warm, as a full frame finds much of them cached
#: (measured on the engine's 42 MiB in a 32 MiB L3: the warm calibration ranked the
#: strategies as the full frames did, the cold one not always). One state for all the
#: candidates of a problem, by the largest (the window foot, shaded N = 1, AMD Zen 3: its
#: face words timed cold and its gradient words warm, the calibration picked the gradient
#: words in 2 of 3 runs, 1.16x slower in frames; every candidate warm or every one cold, the
#: face words in 3 of 3).
COLD_WORKING_SET_LLCS = 4


def calibration_rays(to_grid: np.ndarray, resolution, direction,
                     tiles: int = CALIBRATION_TILES) -> mi.Ray3f:
    """Orthographic rays along the grid-space ``direction``: about ``tiles``
    tiles of :data:`TILE`^2 rays on a lattice over an image of the volume
    (:func:`tile_lattice`) at a frame's pixel spacing (:func:`frame_pixel`), each tile in
    the tiled render's packets and lane order, in world space."""
    d = np.asarray(direction, np.float64)
    d /= np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    n = np.asarray(resolution, np.float64)
    centre = (n - 1.0) / 2.0
    corners = np.array([[x, y, z] for x in (-0.5, n[0] - 0.5) for y in (-0.5, n[1] - 0.5)
                        for z in (-0.5, n[2] - 0.5)]) - centre
    half_u, half_v = np.abs(corners @ u).max(), np.abs(corners @ v).max()
    back = np.abs(corners @ d).max() + 1.0
    pixel = frame_pixel(resolution)
    x, y = (pixel * c for c in _tile_pixels(2.0 * half_u / pixel, 2.0 * half_v / pixel,
                                                       tiles))
    origins = (centre - back * d)[None, :] + (x - half_u)[:, None] * u + (y - half_v)[:, None] * v
    to_world = np.linalg.inv(to_grid)
    o_world = origins @ to_world[:3, :3].T + to_world[:3, 3]
    d_world = to_world[:3, :3] @ d
    d_world /= np.linalg.norm(d_world)
    o = mi.Point3f(*(mi.Float(o_world[:, i].astype(np.float32)) for i in range(3)))
    return mi.Ray3f(o, mi.Vector3f(*(float(c) for c in d_world)))


def frame_pixel(resolution) -> float:
    """The pixel spacing (voxels) of a :data:`FRAME_PIXELS`-wide frame of the grid's
    bounding sphere, as the volume scenes frame it."""
    return float(np.linalg.norm(np.asarray(resolution, np.float64))) / FRAME_PIXELS


def tile_lattice(width: float, height: float, tiles: int = CALIBRATION_TILES
                 ) -> tuple[int, int]:
    """Tiles across and down an image of ``width`` x ``height`` pixels: as near
    ``tiles`` in all as the tiles that fit side by side allow, then the
    lattice nearest the image's aspect."""
    fit_x, fit_y = max(1, int(width // TILE)), max(1, int(height // TILE))
    aspect = math.log(max(width, 1.0) / max(height, 1.0))
    lattices = [(x, y) for x in range(1, min(fit_x, tiles) + 1)
                for y in range(1, min(fit_y, tiles) + 1)]
    return min(lattices, key=lambda xy: (abs(xy[0] * xy[1] - tiles),
                                         abs(math.log(xy[0] / xy[1]) - aspect)))


def _tile_pixels(width: float, height: float, tiles: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres of the calibration tiles (each centred in its lattice cell), in the
    tiled render's order: packets row by row in a tile, lanes row by row in a packet."""
    across, down = tile_lattice(width, height, tiles)
    lane = np.arange(TILE * TILE)
    packet, in_packet = lane // PACKET**2, lane % PACKET**2
    x_in_tile = (packet % (TILE // PACKET)) * PACKET + in_packet % PACKET + 0.5
    y_in_tile = (packet // (TILE // PACKET)) * PACKET + in_packet // PACKET + 0.5
    ty, tx = np.divmod(np.arange(across * down), across)
    x0 = (tx + 0.5) * width / across - TILE / 2
    y0 = (ty + 0.5) * height / down - TILE / 2
    return ((x0[:, None] + x_in_tile[None, :]).ravel(),
            (y0[:, None] + y_in_tile[None, :]).ravel())


class CacheFlush:
    """Evicts the CPU's caches by writing twice its last-level cache: a calibration run of
    a grid whose reads do not fit the cache starts cold, as each tile of a real frame does
    (its tiles' columns come from memory), instead of finding the few columns the
    calibration rays read still cached from the run before."""

    def __init__(self) -> None:
        self.buffer = np.zeros(2 * cpu.cpu_facts()["last_level_cache"] // 8, np.int64)

    def __call__(self) -> None:
        self.buffer += 1


def time_march(march: Callable, rays: list, flush: Callable | None = None,
               compile_first: bool = True) -> tuple[float, list[float]]:
    """``(compile_ms, ms)``: the first run of ``march`` over each ray set (tracing and
    compiling; ``compile_first`` False: none, the kernels are compiled) and the fastest of
    the timed runs after it (each after ``flush()``, if given; their number as
    :data:`CALIBRATION_REPEATS` says), a ray set each. A timed run is the march's kernels
    alone, traced before the clock starts: a frame replays its recorded march
    (:mod:`~mi_opacorr.frozen_march`) and pays no trace, while a calibration's trace takes
    as long as its kernels and longer the more the march does."""
    # Measured ad hoc (the foot, lacroute N = 1, 8192 rays, AMD Zen 3): the trace took
    # 0.8-2.3 ms a view against kernels of 2.4-4.7 ms, 0.5-0.9 ms more with the skips (more
    # code), so timed with it the skips took 0.98-1.17x the plain march's time where the
    # kernels alone took 0.74-1.04x and the frames 0.74-0.84x.
    compile_ms, fastest = 0.0, []
    for ray in rays:
        runs = [] if compile_first else [0.0]
        while len(runs) < 1 + MIN_REPEATS or (len(runs) < 1 + CALIBRATION_REPEATS
                                               and sum(runs[1:]) < MIN_TIMED_MS):
            start = time.perf_counter()
            out = march(ray)
            if runs:  # a timed run: its kernels alone, after the flush
                if flush is not None:
                    flush()
                start = time.perf_counter()
            dr.eval(*out)
            dr.sync_thread()
            runs.append(1e3 * (time.perf_counter() - start))
        compile_ms += runs[0]
        fastest.append(min(runs[1:]))
    return compile_ms, fastest


#: Dr.Jit core's C entry points for the LLVM backend's work-block size (lanes a thread takes
#: at a time; 16384 by default): not exposed in Python, found by their symbols.
_BLOCK_SIZE_SYMBOLS = ("_Z19jit_llvm_block_sizev", "_Z23jit_llvm_set_block_sizej")

#: Work blocks a core gets in a calibration march (more than one, so both threads of a
#: 2-core machine and every core of a larger one share the rays as in a full frame).
BLOCKS_PER_CORE = 2


@contextlib.contextmanager
def blocks_for(lanes: int):
    """Within: Dr.Jit's LLVM work blocks sized so ``lanes`` rays keep every core busy (a
    calibration's 8192 rays would be one 16384-lane block: one thread, and a thread alone
    has the memory bandwidth of two); restored after. Where Dr.Jit's core library lacks
    the entry points, nothing changes."""
    try:
        core = ctypes.CDLL(str(Path(dr.__file__).parent / "libdrjit-core.so"))
        get, put = (getattr(core, name) for name in _BLOCK_SIZE_SYMBOLS)
    except (OSError, AttributeError):
        yield
        return
    get.restype = ctypes.c_uint32
    put.argtypes = [ctypes.c_uint32]
    before = get()
    # Dr.Jit aborts the process unless the size is a power of two above the packet width
    smallest = 2 * max(16, cpu.cpu_facts()["vector_lanes"])
    share = max(smallest, lanes // (BLOCKS_PER_CORE * cpu.cpu_facts()["cores"]))
    put(min(before, 1 << (share.bit_length() - 1)))
    try:
        yield
    finally:
        put(before)


def calibrate(candidates: list[ReadStrategy], install: Callable[[ReadStrategy], None],
              march: Callable, grid, working_set: Callable[[ReadStrategy], int],
              views: tuple = CALIBRATION_VIEWS) -> tuple[dict, float]:
    """``(timings_ms, compile_ms)``: :func:`calibrate_views`, each candidate's times summed
    over the views."""
    per_view, compile_ms = calibrate_views(candidates, install, march, grid, working_set,
                                           views)
    return {name: round(sum(ms), 3) for name, ms in per_view.items()}, compile_ms


def calibrate_views(candidates: list[ReadStrategy], install: Callable[[ReadStrategy], None],
                    march: Callable, grid, working_set: Callable[[ReadStrategy], int],
                    views: tuple = CALIBRATION_VIEWS, tiles: int = CALIBRATION_TILES
                    ) -> tuple[dict, float]:
    """``({name: [ms a view]}, compile_ms)``: each candidate installed and its march over the
    calibration rays of ``grid`` along ``views`` (``tiles`` tiles a view) timed
    (:func:`time_march`, in :data:`CALIBRATION_ROUNDS` interleaved rounds, the fastest round
    a view), every one from cold caches where the largest ``working_set(strategy)`` (the
    data and its tables, bytes) exceeds :data:`COLD_WORKING_SET_LLCS` last-level caches."""
    rays = [calibration_rays(grid.to_grid, grid.resolution, d, tiles) for d in views]
    with blocks_for(dr.width(rays[0].o)):
        return _calibrate(candidates, install, march, rays, working_set)


def _calibrate(candidates, install, march, rays: list, working_set) -> tuple[dict, float]:
    """:data:`CALIBRATION_ROUNDS` rounds over the candidates, every other one in reverse
    order (the last installed goes first: one table build fewer), the rounds after the first
    over its contenders only (:func:`contenders`), each candidate's fastest round a view
    (``{name: [ms a view]}``). Every candidate is timed in one cache state: from cold
    caches where the largest working set exceeds :data:`COLD_WORKING_SET_LLCS` last-level caches."""
    llc = cpu.cpu_facts()["last_level_cache"]
    cold = max(working_set(s) for s in candidates) > COLD_WORKING_SET_LLCS * llc
    flush = CacheFlush() if cold else None
    fastest, compile_total = {}, 0.0
    order, installed = list(candidates), None
    for round_index in range(CALIBRATION_ROUNDS):
        for strategy in order:
            if strategy is not installed:
                install(strategy)
                installed = strategy
            compile_ms, ms = time_march(march, rays, flush, compile_first=round_index == 0)
            best = fastest.setdefault(strategy.name, ms)
            fastest[strategy.name] = [min(a, b) for a, b in zip(best, ms, strict=True)]
            compile_total += compile_ms
        order = contenders(order[::-1], {name: sum(ms) for name, ms in fastest.items()})
        if len(order) < 2:  # another round cannot change the pick
            break
    return {name: [round(v, 3) for v in ms] for name, ms in fastest.items()}, compile_total


#: Candidates within this fraction of the fastest after a round are timed again; slower ones
#: are out. Wide, since one burst of load on a shared machine can double a strategy's first
#: round: the engine's shaded N = 5 window calibration (bench_user_path_zen3_window, AMD
#: Zen 3) timed the face words at four times their own N = 2 time where other problems took
#: twice, a quarter slower than the gradient words, and a 25 % margin left them out of the
#: round that would have found them 1.5x faster (bench_calibration_views_zen3_window's frames
#: as committed at 934c59e).
CONTENDER_MARGIN = 1.0


def contenders(order: list, totals: dict[str, float]) -> list:
    """The candidates of ``order`` within :data:`CONTENDER_MARGIN` of the fastest total."""
    fastest = min(totals.values())
    return [s for s in order if totals[s.name] <= fastest * (1.0 + CONTENDER_MARGIN)]
