"""The read planner: which :mod:`~mi_opacorr.read_strategies` strategy renders fastest on this
machine, measured here, remembered on disk (FFTW's planner and its wisdom files are the
model).

At the first render of an integrator whose ``read_strategy`` is ``auto`` (JIT variants, grids
of at least :data:`PLANNER_MIN_VOXELS`), each applicable strategy is installed in turn and
times the render's own march over a few thousand rays (:mod:`mi_opacorr.calibration`). The
winner (:func:`choose`) is installed and stored in the plan cache, keyed by CPU (model, LLVM
target, lanes, cores), variant, data type, size class, transfer and N: the next load of a
like volume on this machine takes it at once and measures nothing. Whether empty-space
skipping pays where a grid's share of empty cells leaves it open (``plans.skipping_pays``)
is measured and cached alike (:func:`plan_skipping`). A corrupt cache file is ignored with a
log line. Every strategy gives the same image, so the choice changes speed
only.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mitsuba as mi

from . import calibration, cpu, read_strategies
from .read_strategies import Need, ReadStrategy

#: Smaller grids keep the built-in order: below 2^20 voxels (about 100^3) every strategy's
#: data sit in the caches and the strategies' times differ less than the calibration costs.
#: Above it they need not (the tooth, 103 x 94 x 161, shaded N = 5, AMD Zen 3: its -z frames
#: 1.65x faster with the face words than with the built-in order's in-cache float table).
PLANNER_MIN_VOXELS = 2**20

#: Strategies within this fraction of the fastest count as tied: the one with the smallest
#: tables wins (less memory for the same speed; a difference this small is within the
#: calibration's noise on a shared machine).
TIE_FRACTION = 0.03

#: The plan cache's file name, and the format version of its entries (2: the calibration
#: rays of grids whose axis views march twins run along -x, not -z; 3: skips over 4^3
#: macro cells, whose break-even the earlier entries did not measure; 4: shaded samples
#: lit only where visible, which the strategies that read gradient words gain from; 5: the
#: calibration rays in a frame's tiles at its pixel spacing, timed in interleaved rounds;
#: 6: skips along an axis looked up once a cell, in the rows' bits, which moves the
#: break-even of skipping, and chosen apart for the axis views and the oblique ones; 7: the
#: timed runs the kernels alone, without the march's trace, the skips over 32 tiles a view,
#: and the second round over every candidate within twice the fastest).
CACHE_FILE = "read_plans.json"
CACHE_VERSION = 7
#: The environment variable that moves the plan cache's folder.
CACHE_DIR_VARIABLE = "MI_OPACORR_CACHE_DIR"


def cache_dir() -> Path:
    """``$MI_OPACORR_CACHE_DIR``, else ``$XDG_CACHE_HOME/mi-opacorr`` (``~/.cache``)."""
    explicit = os.environ.get(CACHE_DIR_VARIABLE)
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mi-opacorr"


def plan_key(bits: int | str, voxels: int, transfer: str, oversampling: int,
             empty_share: float | None = None) -> str:
    """The cache key of a problem on this machine: CPU, variant, data type, size class
    (``2^round(log2 voxels)``: tables of like size meet the caches alike), transfer, N and
    the share of macro cells the transfer function leaves empty (:func:`share_class`)."""
    facts = cpu.cpu_facts()
    size_class = round(math.log2(max(voxels, 1)))
    return (f"{facts['model']}|{facts['llvm_target']}|{facts['vector_lanes']}|"
            f"{facts['cores']}|{mi.variant()}|{bits}|2^{size_class}|{transfer}|N{oversampling}"
            f"|{share_class(empty_share)}")


def share_class(empty_share: float | None) -> str:
    """A plan key's empty-cell field: the share to a tenth (``empty0.6``; a window preset
    leaves more of a CT empty than the thin ramp, and its rays end sooner: the fastest read
    can differ), ``empty-`` where the march neither clips nor skips by the cells."""
    if empty_share is None:
        return "empty-"
    return f"empty{math.floor(10.0 * empty_share) / 10.0:.1f}"


def this_machine_plans(bits: int | str, voxels: int, cache: PlanCache | None = None
                       ) -> list[tuple[str, dict]]:
    """``(problem, entry)`` of the cached plans of this CPU for a grid of ``bits`` and
    ``voxels`` (``problem``: variant, transfer, N and empty share), for ``mi-opacorr info``."""
    facts = cpu.cpu_facts()
    machine = [facts["model"], facts["llvm_target"], str(facts["vector_lanes"]),
               str(facts["cores"])]
    size_class = f"2^{round(math.log2(max(voxels, 1)))}"
    out = []
    for key, entry in sorted((cache or PlanCache()).load().items()):
        fields = key.split("|")
        if len(fields) == 10 and fields[:4] == machine and fields[5:7] == [str(bits),
                                                                           size_class]:
            out.append((" ".join(fields[i] for i in (4, 7, 8, 9)), entry))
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
         march: Callable, cache: PlanCache | None = None,
         views: tuple = calibration.CALIBRATION_VIEWS) -> dict:
    """The read choice of a grid: from the cache where it holds timings of every applicable
    strategy, else measured (:func:`calibrate` along ``views``) and stored. Installs the
    chosen strategy; returns ``{strategy, reason, timings_ms, ...}`` for the logs."""
    cache = cache or PlanCache()
    candidates = read_strategies.applicable(grid, need)
    sizes = {s.name: s.table_bytes(grid, need) for s in candidates}
    chosen = cached_choice(grid, need, key, cache)
    if chosen is not None:
        install(read_strategies.BY_NAME[chosen])
        return {"strategy": chosen, "reason": f"plan cache ({cache.path})"}
    start = time.perf_counter()
    timings, compile_ms = calibration.calibrate(candidates, install, march, grid,
                                                lambda s: data_bytes(grid) + sizes[s.name],
                                                views)
    chosen = choose(timings, sizes)
    install(read_strategies.BY_NAME[chosen])
    seconds = time.perf_counter() - start
    cache.put(key, cache_entry(timings, chosen))
    return {"strategy": chosen, "reason": "measured", "timings_ms": timings,
            "calibration_s": round(seconds, 3), "compile_ms": round(compile_ms, 1)}


def data_bytes(grid) -> int:
    """The bytes of the grid's own data (packed words, or float32 values)."""
    return grid.data().nbytes if grid.compact else 4 * grid.voxels


def cache_entry(timings: dict, chosen: str) -> dict:
    """A plan cache entry: the calibration's timings and the choice, on this CPU, today."""
    return {"version": CACHE_VERSION, "timings_ms": timings, "chosen": chosen,
            "cpu": cpu.describe(), "date": time.strftime("%Y-%m-%d")}


#: The two marches :func:`plan_skipping` times: stepping over empty cubes, or not.
SKIP, MARCH = "skip", "march"


@dataclass(frozen=True)
class _Marching:
    name: str  # SKIP or MARCH, as the calibration names what it times


def skip_key(read_key: str, correction: str, fraction: float) -> str:
    """The cache key of a skipping choice: the read plan's problem, the correction (its
    cost a sample) and the share of empty cells, to a tenth (the break-even is smooth)."""
    return f"{read_key}|skip|{correction}|{math.floor(10.0 * fraction) / 10.0:.1f}"


#: How much faster the calibration march must run with the skips to take them: below it the
#: plain march, the simpler kernel (within it the frames' gain is a few percent either way,
#: and the calibration's sample of the rays moves by about as much between runs on a shared
#: machine). bench_skipping's margins summary replays the choice for other margins: in three
#: runs on AMD Zen 3 (36 configurations each) 5 % picked the faster march in 32, 31 and 31,
#: 10 % in 28, 30 and 31, no margin in 28, 30 and 27.
SKIP_MARGIN = 0.05


def choose_skipping(timings: dict[str, float]) -> bool:
    """Skip where it is faster by more than :data:`SKIP_MARGIN`."""
    return timings[SKIP] < timings[MARCH] * (1.0 - SKIP_MARGIN)


#: The two classes of view whose skipping is chosen apart: rays exactly along a grid axis
#: (their skips read the rows' bits, march.row_skips) and all others (the cube's lookup a
#: step): skipping can pay along the axes where it loses obliquely (bench_skip_lookups).
AXIS, OBLIQUE = "axis", "oblique"


def view_class(direction) -> str:
    """:data:`AXIS` for a direction along a grid axis (two of its components 0), else
    :data:`OBLIQUE`."""
    return AXIS if sum(1 for c in direction if c == 0.0) == 2 else OBLIQUE


def class_timings(per_view: dict[str, list[float]], views: tuple) -> dict[str, dict]:
    """``{class: {march: ms}}``: the calibration's times a view summed over the views of
    each :func:`view_class` among ``views``."""
    out: dict[str, dict] = {}
    for i, direction in enumerate(views):
        timings = out.setdefault(view_class(direction), {})
        for name, ms in per_view.items():
            timings[name] = round(timings.get(name, 0.0) + ms[i], 3)
    return out


def skip_choices(classes: dict[str, dict]) -> dict[str, bool]:
    """``{class: skips}`` of :func:`class_timings`; a class the calibration did not time
    takes the choice of all its views together."""
    total = {name: sum(t[name] for t in classes.values()) for name in (SKIP, MARCH)}
    return {c: choose_skipping(classes.get(c, total)) for c in (AXIS, OBLIQUE)}


def cached_skipping(key: str, cache: PlanCache | None = None) -> dict[str, bool] | None:
    """The cached skipping choices of ``key`` (:func:`skip_choices`), or None."""
    entry = (cache or PlanCache()).get(key)
    if entry is None or set(entry.get("classes_ms", {}).get(AXIS, {})) != {SKIP, MARCH}:
        return None
    return skip_choices(entry["classes_ms"])


def plan_skipping(grid, key: str, toggle: Callable[[bool], None], march: Callable,
                  cache: PlanCache | None = None,
                  views: tuple = calibration.CALIBRATION_VIEWS) -> dict:
    """Time the render's march over the calibration rays (along ``views``, in
    :data:`~mi_opacorr.calibration.SKIP_CALIBRATION_TILES` tiles a view) with and
    without the steps over empty cubes (``toggle(on)``), choose for the axis views and the
    oblique ones apart (:func:`skip_choices`), store it; ``{skipping, timings_ms,
    classes_ms, calibration_s}`` for the logs (``skipping``: ``{class: on}``)."""
    cache = cache or PlanCache()
    start = time.perf_counter()
    per_view, _ = calibration.calibrate_views([_Marching(SKIP), _Marching(MARCH)],
                                              lambda option: toggle(option.name == SKIP),
                                              march, grid, lambda _: data_bytes(grid), views,
                                              calibration.SKIP_CALIBRATION_TILES)
    classes = class_timings(per_view, views)
    chosen = skip_choices(classes)
    timings = {name: round(sum(ms), 3) for name, ms in per_view.items()}
    entry = cache_entry(timings, " ".join(f"{c}:{SKIP if on else MARCH}"
                                          for c, on in chosen.items()))
    cache.put(key, {**entry, "classes_ms": classes})
    return {"skipping": chosen, "timings_ms": timings, "classes_ms": classes,
            "calibration_s": round(time.perf_counter() - start, 3)}


class Reads:
    """How one integrator reads its grid: the strategy installed (:attr:`strategy`, its
    second table :attr:`packed`) and why (:attr:`choice`). At load: ``read_strategy``
    forced, or (``auto``) the cached plan of a grid like this on this CPU, else the first
    that applies; :meth:`settle` measures before the first render where nothing is cached
    and the planner applies (``jit``: a JIT variant; a whole grid, not a bricked render's
    slab, of at least :data:`PLANNER_MIN_VOXELS` with more than one way to read it)."""

    def __init__(self, grid, need: Need, read_strategy: str, jit: bool, transfer: str,
                 oversampling: int, empty_share: float | None = None) -> None:
        self.grid, self.need = grid, need
        self.strategy, self.packed = None, None
        words = grid.data() if grid.compact else None
        bits = f"uint{words.layout.bits}" if words is not None else "float32"
        self._problem = (bits, grid.voxels, transfer, oversampling)
        self.key = plan_key(*self._problem, empty_share)
        self.measures = (read_strategy == read_strategies.AUTO and jit
                         and grid.slab_depth is None and grid.voxels >= PLANNER_MIN_VOXELS
                         and len(read_strategies.applicable(grid, need)) > 1)
        self.settled = True
        if read_strategy != read_strategies.AUTO:
            strategy, reason = read_strategies.forced(read_strategy, grid, need), "forced"
        elif not self.measures:
            strategy, reason = read_strategies.default(grid, need), "the built-in order"
        else:
            cache = PlanCache()
            cached = cached_choice(grid, need, self.key, cache)
            self.settled = cached is not None
            strategy, reason = ((read_strategies.BY_NAME[cached], f"plan cache ({cache.path})")
                                if self.settled else (read_strategies.default(grid, need),
                                "the built-in order until the first render measures"))
        self.install(strategy)
        self.choice = {"strategy": strategy.name, "reason": reason}

    def follow_transfer(self, empty_share: float | None) -> bool:
        """A new transfer function: where its share of empty cells moves the plan's key,
        the cached plan of the new key, else a measurement at the next render (the current
        strategy reads until then). True where another strategy was installed."""
        key = plan_key(*self._problem, empty_share)
        if key == self.key or not self.measures:
            self.key = key
            return False
        self.key = key
        cache = PlanCache()
        cached = cached_choice(self.grid, self.need, key, cache)
        self.settled = cached is not None
        if cached is None:
            self.choice = {"strategy": self.strategy.name,
                           "reason": "as before until the next render measures"}
            return False
        changed = cached != self.strategy.name
        if changed:
            self.install(read_strategies.BY_NAME[cached])
        self.choice = {"strategy": cached, "reason": f"plan cache ({cache.path})"}
        return changed

    def install(self, strategy: ReadStrategy) -> None:
        """Read through ``strategy`` from now on (its tables built, the old ones freed
        first)."""
        self.packed = None
        self.packed = strategy.install(self.grid, self.need)
        self.strategy = strategy

    def settle(self, march: Callable, views: tuple = calibration.CALIBRATION_VIEWS) -> None:
        """Measure once (:func:`plan`, along ``views``) where :meth:`__init__` left the
        choice open."""
        if self.settled:
            return
        self.settled = True
        self.choice = plan(self.grid, self.need, self.key, self.install, march, views=views)
        mi.Log(mi.LogLevel.Info, "opacorr: " + describe(self.choice))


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
    line += ")"
    if "skipping" in choice:
        line += "; " + describe_skipping(choice["skipping"])
    return line


def describe_skipping(choice: dict) -> str:
    """One line: where the march skips empty space and the timings it was chosen by."""
    on = choice["skipping"]
    where = ", ".join(f"{'along the axes' if c == AXIS else 'obliquely'} "
                      f"{'on' if on[c] else 'off'}" for c in (AXIS, OBLIQUE))
    measured = "; ".join(f"{c}: {SKIP} {t[SKIP]:.1f} ms, {MARCH} {t[MARCH]:.1f} ms"
                         for c, t in choice["classes_ms"].items())
    return (f"empty-space skipping {where} (measured: {measured}; "
            f"{choice['calibration_s']:.2f} s)")
