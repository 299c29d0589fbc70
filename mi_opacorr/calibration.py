"""The planner's measurement: the render's own march timed over a few thousand rays.

:func:`calibration_rays` makes orthographic rays along each of :data:`CALIBRATION_VIEWS`
(:data:`TWIN_CALIBRATION_VIEWS` where axis views march twins):
about :data:`CALIBRATION_TILES` tiles of 8 x 8 rays on a lattice over an image of the volume
at a pixel a voxel, in the tiled render's 4 x 4 packets. :func:`calibrate` installs each
strategy and :func:`time_march` runs the march once (compiling, timed apart) and then a few
times more, the fastest counting; the caches are evicted before each timed run where the
data and tables exceed the last-level cache many times (:class:`CacheFlush`), and Dr.Jit's
work blocks are sized so every core shares the rays (:func:`blocks_for`).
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

from . import cpu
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

#: Tiles of 8 x 8 rays a view (8192 rays), spread on a lattice over the whole image: the
#: image's content is sampled evenly (air and object in their share), and each tile's four
#: 4 x 4-pixel packets share the bricks under them as the packets of a full frame's tile do.
CALIBRATION_TILES = 128
TILE = 8
PACKET = 4

#: Timed runs a strategy and view after the compiling one, the fastest counting: at least
#: :data:`MIN_REPEATS`, more (up to :data:`CALIBRATION_REPEATS`) while they add up to less
#: than :data:`MIN_TIMED_MS` (short runs are the noisiest on a shared machine).
CALIBRATION_REPEATS = 6
MIN_REPEATS = 2
MIN_TIMED_MS = 30.0

#: Working sets (data and tables) above this many last-level caches are timed from cold
#: caches (:class:`CacheFlush`); smaller ones warm, as a full frame finds much of them cached
#: (measured on the engine's 42 MiB in a 32 MiB L3: the warm calibration ranked the
#: strategies as the full frames did, the cold one not always).
COLD_WORKING_SET_LLCS = 4

def calibration_rays(to_grid: np.ndarray, resolution, direction) -> mi.Ray3f:
    """Orthographic rays along the grid-space ``direction``: about :data:`CALIBRATION_TILES`
    tiles of :data:`TILE`^2 rays on a lattice over an image of the volume at a pixel a voxel
    (:func:`tile_lattice`), each tile in 4 x 4 packets (the tiled render's lane order), in
    world space."""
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
    x, y = _tile_pixels(2.0 * half_u, 2.0 * half_v)
    origins = (centre - back * d)[None, :] + (x - half_u)[:, None] * u + (y - half_v)[:, None] * v
    to_world = np.linalg.inv(to_grid)
    o_world = origins @ to_world[:3, :3].T + to_world[:3, 3]
    d_world = to_world[:3, :3] @ d
    d_world /= np.linalg.norm(d_world)
    o = mi.Point3f(*(mi.Float(o_world[:, i].astype(np.float32)) for i in range(3)))
    return mi.Ray3f(o, mi.Vector3f(*(float(c) for c in d_world)))


def tile_lattice(width: float, height: float) -> tuple[int, int]:
    """Tiles across and down the image: about :data:`CALIBRATION_TILES` in the image's
    aspect, at most as many as fit side by side."""
    spacing = math.sqrt(width * height / CALIBRATION_TILES)
    across = max(1, min(round(width / spacing), int(width // TILE) or 1))
    down = max(1, min(round(height / spacing), int(height // TILE) or 1))
    return across, down


def _tile_pixels(width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres (a pixel a voxel) of the calibration tiles, in packet order."""
    across, down = tile_lattice(width, height)
    xs, ys = [], []
    for ty in range(down):
        for tx in range(across):
            x0 = (tx + 0.5) * width / across - TILE / 2  # the tile's centre in its cell
            y0 = (ty + 0.5) * height / down - TILE / 2
            for py in range(0, TILE, PACKET):
                for px in range(0, TILE, PACKET):
                    for j in range(PACKET):
                        for i in range(PACKET):
                            xs.append(x0 + px + i + 0.5)
                            ys.append(y0 + py + j + 0.5)
    return np.array(xs), np.array(ys)


class CacheFlush:
    """Evicts the CPU's caches by writing twice its last-level cache: a calibration run of
    a grid whose reads do not fit the cache starts cold, as each tile of a real frame does
    (its tiles' columns come from memory), instead of finding the few columns the
    calibration rays read still cached from the run before."""

    def __init__(self) -> None:
        self.buffer = np.zeros(2 * cpu.cpu_facts()["last_level_cache"] // 8, np.int64)

    def __call__(self) -> None:
        self.buffer += 1


def time_march(march: Callable, rays: list, flush: Callable | None = None
               ) -> tuple[float, float]:
    """``(compile_ms, ms)``: the first run of ``march`` over each ray set (compiling) and
    the fastest of the timed runs after it (each after ``flush()``, if given; their number
    as :data:`CALIBRATION_REPEATS` says), summed over the sets."""
    compile_ms = total_ms = 0.0
    for ray in rays:
        runs = []
        while len(runs) < 1 + MIN_REPEATS or (len(runs) < 1 + CALIBRATION_REPEATS
                                               and sum(runs[1:]) < MIN_TIMED_MS):
            if flush is not None and runs:
                flush()
            start = time.perf_counter()
            dr.eval(*march(ray))
            dr.sync_thread()
            runs.append(1e3 * (time.perf_counter() - start))
        compile_ms += runs[0]
        total_ms += min(runs[1:])
    return compile_ms, total_ms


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
    """``(timings_ms, compile_ms)``: each candidate installed and its march over the
    calibration rays of ``grid`` along ``views`` timed (:func:`time_march`, summed over the
    views), from cold caches where its ``working_set(strategy)`` (the data and its tables,
    bytes) exceeds :data:`COLD_WORKING_SET_LLCS` last-level caches."""
    rays = [calibration_rays(grid.to_grid, grid.resolution, d) for d in views]
    with blocks_for(dr.width(rays[0].o)):
        return _calibrate(candidates, install, march, rays, working_set)


def _calibrate(candidates, install, march, rays: list, working_set) -> tuple[dict, float]:
    timings, compile_total = {}, 0.0
    flush = None
    for strategy in candidates:
        install(strategy)
        cold = working_set(strategy) > COLD_WORKING_SET_LLCS * cpu.cpu_facts()[
            "last_level_cache"]
        if cold and flush is None:
            flush = CacheFlush()
        compile_ms, ms = time_march(march, rays, flush if cold else None)
        timings[strategy.name] = round(ms, 3)
        compile_total += compile_ms
    return timings, compile_total
