"""The read planner: which :mod:`~mi_opacorr.read_strategies` strategy renders fastest on this
machine, measured here, remembered on disk (FFTW's planner and its wisdom files are the
model).

At the first render of an integrator whose ``read_strategy`` is ``auto`` (JIT variants, grids
of at least :data:`PLANNER_MIN_VOXELS`), each applicable strategy is installed in turn and
times a short calibration march: the render's own kernel (its correction, N, transfer
function and lights) over :data:`CALIBRATION_TILES` tiles of 32 x 32 rays spread over an
orthographic image of the volume (a pixel a voxel, as a full render), along each of
:data:`CALIBRATION_VIEWS`; its first run compiles (timed apart), the next
:data:`CALIBRATION_REPEATS` are timed and the fastest kept. The winner (:func:`choose`) is
installed and stored in the plan cache, keyed by CPU (model, LLVM target, lanes, cores),
variant, data type, size class, transfer and N: the next load of a like volume on this
machine takes it at once and measures nothing. A corrupt cache file is ignored with a log
line. Every strategy gives the same image, so the choice changes speed only.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from . import cpu, read_strategies
from .read_strategies import Need, ReadStrategy

#: Smaller grids keep the built-in order: below 128^3 voxels every strategy's data sit in the
#: caches and the strategies' times differ less than the calibration costs.
PLANNER_MIN_VOXELS = 128**3

#: Grid-space directions of the calibration rays: along -z (the CLI's default view), along
#: +x (the axis views' specializations) and oblique (the CLI's ``30,20`` view: azimuth 30,
#: elevation 20 degrees; the general case).
CALIBRATION_VIEWS = ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0),
                     (-0.81379768, -0.46984631, -0.34202014))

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

#: Strategies within this fraction of the fastest count as tied: the one with the smallest
#: tables wins (less memory for the same speed; well above the 1-2 % run-to-run spread of
#: the warm calibration runs measured here).
TIE_FRACTION = 0.03

#: The plan cache's file name, and the format version of its entries.
CACHE_FILE = "read_plans.json"
CACHE_VERSION = 1


def cache_dir() -> Path:
    """``$MI_OPACORR_CACHE_DIR``, else ``$XDG_CACHE_HOME/mi-opacorr`` (``~/.cache``)."""
    explicit = os.environ.get("MI_OPACORR_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mi-opacorr"


def plan_key(bits: int | str, voxels: int, transfer: str, oversampling: int) -> str:
    """The cache key of a problem on this machine: CPU, variant, data type, size class
    (``2^round(log2 voxels)``: tables of like size meet the caches alike), transfer, N."""
    facts = cpu.cpu_facts()
    size_class = round(math.log2(max(voxels, 1)))
    return (f"{facts['model']}|{facts['llvm_target']}|{facts['vector_lanes']}|"
            f"{facts['cores']}|{mi.variant()}|{bits}|2^{size_class}|{transfer}|N{oversampling}")


def this_machine_plans(bits: int | str, voxels: int, cache: PlanCache | None = None
                       ) -> list[tuple[str, dict]]:
    """``(problem, entry)`` of the cached plans of this CPU for a grid of ``bits`` and
    ``voxels`` (``problem``: variant, transfer and N), for ``mi-opacorr info``."""
    facts = cpu.cpu_facts()
    machine = [facts["model"], facts["llvm_target"], str(facts["vector_lanes"]),
               str(facts["cores"])]
    size_class = f"2^{round(math.log2(max(voxels, 1)))}"
    out = []
    for key, entry in sorted((cache or PlanCache()).load().items()):
        fields = key.split("|")
        if len(fields) == 9 and fields[:4] == machine and fields[5:7] == [str(bits), size_class]:
            out.append((f"{fields[4]} {fields[7]} {fields[8]}", entry))
    return out


def choose(timings: dict[str, float], table_bytes: dict[str, int]) -> str:
    """The fastest strategy, deterministic for given timings: among those within
    :data:`TIE_FRACTION` of the fastest, the one with the smallest tables, then by name."""
    fastest = min(timings.values())
    tied = [name for name, ms in timings.items() if ms <= fastest * (1.0 + TIE_FRACTION)]
    return min(tied, key=lambda name: (table_bytes.get(name, 0), name))


#: The corrupt contents of each cache file already reported (one log line each).
_REPORTED: dict[Path, set] = {}


class PlanCache:
    """The JSON file of measured plans (key -> entry); unreadable or corrupt: empty, with a
    log line; written atomically (a concurrent reader never sees half a file)."""

    def __init__(self, directory: Path | None = None) -> None:
        self.path = (directory or cache_dir()) / CACHE_FILE

    def load(self) -> dict:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except OSError as error:
            _log(f"opacorr: plan cache {self.path} unreadable ({error}); measuring again")
            return {}
        try:
            entries = json.loads(text)
            if not isinstance(entries, dict):
                raise ValueError("not a JSON object")
        except ValueError as error:
            if text not in _REPORTED.setdefault(self.path, set()):  # one line a content
                _REPORTED[self.path].add(text)
                _log(f"opacorr: plan cache {self.path} is corrupt ({error}); ignoring it "
                     "and measuring again")
            return {}
        return {k: v for k, v in entries.items() if _valid_entry(v)}

    def get(self, key: str) -> dict | None:
        return self.load().get(key)

    def put(self, key: str, entry: dict) -> None:
        entries = self.load()
        entries[key] = entry
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            partial = self.path.with_suffix(f".{os.getpid()}.tmp")
            partial.write_text(json.dumps(entries, indent=1, sort_keys=True) + "\n")
            os.replace(partial, self.path)
        except OSError as error:
            _log(f"opacorr: could not write the plan cache {self.path} ({error}); the choice "
                 "holds for this process only")


def _valid_entry(entry) -> bool:
    return (isinstance(entry, dict) and entry.get("version") == CACHE_VERSION
            and isinstance(entry.get("timings_ms"), dict)
            and all(isinstance(v, int | float) for v in entry["timings_ms"].values()))


def _log(message: str) -> None:
    mi.Log(mi.LogLevel.Warn, message)


# --------------------------------------------------------------------------- calibration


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
              march: Callable, rays: list, working_set: Callable[[ReadStrategy], int]
              ) -> tuple[dict, float]:
    """``(timings_ms, compile_ms)``: each candidate installed and its calibration march
    timed (:func:`time_march`), from cold caches where its ``working_set(strategy)`` (the
    data and its tables, bytes) exceeds :data:`COLD_WORKING_SET_LLCS` last-level caches."""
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


def cached_choice(grid, need: Need, key: str, cache: PlanCache) -> str | None:
    """The cached choice among the strategies applicable to ``grid``, or None where the
    cache lacks the timings of one of them."""
    entry = cache.get(key)
    candidates = read_strategies.applicable(grid, need)
    if entry is None or not all(s.name in entry["timings_ms"] for s in candidates):
        return None
    return choose({s.name: entry["timings_ms"][s.name] for s in candidates},
                  {s.name: s.table_bytes(grid, need) for s in candidates})


def plan(grid, need: Need, key: str, install: Callable[[ReadStrategy], None],
         march: Callable, cache: PlanCache | None = None) -> dict:
    """The read choice of a grid: from the cache where it holds timings of every applicable
    strategy, else measured (:func:`calibrate`) and stored. Installs the chosen strategy;
    returns ``{strategy, reason, timings_ms, ...}`` for the logs."""
    cache = cache or PlanCache()
    candidates = read_strategies.applicable(grid, need)
    sizes = {s.name: s.table_bytes(grid, need) for s in candidates}
    chosen = cached_choice(grid, need, key, cache)
    if chosen is not None:
        install(read_strategies.BY_NAME[chosen])
        return {"strategy": chosen, "reason": f"plan cache ({cache.path})"}
    start = time.perf_counter()
    rays = [calibration_rays(grid.to_grid, grid.resolution, d) for d in CALIBRATION_VIEWS]
    data_bytes = grid.data().nbytes if grid.compact else 4 * grid.voxels
    with blocks_for(dr.width(rays[0].o)):
        timings, compile_ms = calibrate(candidates, install, march, rays,
                                        lambda s: data_bytes + sizes[s.name])
    chosen = choose(timings, sizes)
    install(read_strategies.BY_NAME[chosen])
    seconds = time.perf_counter() - start
    cache.put(key, {"version": CACHE_VERSION, "timings_ms": timings, "chosen": chosen,
                    "cpu": cpu.describe(), "date": time.strftime("%Y-%m-%d")})
    return {"strategy": chosen, "reason": "measured", "timings_ms": timings,
            "calibration_s": round(seconds, 3), "compile_ms": round(compile_ms, 1)}


def describe(choice: dict) -> str:
    """One line for the render log and ``mi-opacorr info``."""
    timings = ", ".join(f"{name} {ms:.1f} ms" for name, ms in
                        sorted(choice.get("timings_ms", {}).items(), key=lambda kv: kv[1]))
    line = f"read strategy {choice['strategy']} ({choice['reason']}"
    if timings:
        line += f"; calibration march: {timings}"
    if "calibration_s" in choice:
        line += (f"; {choice['calibration_s']:.2f} s in all, of which compiling "
                 f"{choice['compile_ms'] / 1e3:.2f} s")
    return line + ")"
