"""Declarative scene-file experiments: ``mi-opacorr sweep EXPERIMENT.toml``.

An experiment file names scene files, a grid of scene parameters (their ``<default>``s) and a
reference; every combination is rendered, its image written as EXR, and one row per cell
appended to ``metrics.csv`` (parameters, median warm render time with min/max, median kernel
time and compile time apart (:mod:`mi_opacorr.timing`), mean intensity, mean/max absolute
error and PSNR of the intensity against the reference). A
rerun skips the cells already in ``metrics.csv`` whose image exists, so an interrupted
sweep resumes.

Example::

    [sweep]
    name = "fig7"                            # output folder: <out>/<name>
    scenes = ["scenes/marschner_lobb.xml"]   # relative to the experiment file
    reference = "gold"                       # "gold" (analytic ML), an EXR path, "none"
                                             # (timings only), or a table of parameters
                                             # overriding the cell's to render the
                                             # reference, e.g. {oversampling = 64}
    timing = "interleaved"                   # "warm" (default): each cell compiled, then
                                             # timed once; "interleaved": all cells compiled,
                                             # then timed round-robin `repeats` times
    repeats = 5
    backend = "local"                        # or "ray" (pip install ray): cells as Ray tasks
    [fixed]
    resolution = 64
    termination_threshold = 1

    [parameters]                             # every combination of these
    correction = ["none", "lacroute", "newman"]
    oversampling = [1, 5]

    [[cells]]                                # and these cells besides (over [fixed])
    correction = "lacroute"
    jitter = true
    spp = 16

``spp`` (samples per pixel) is the one key that is not a scene parameter: it is passed to
``mi.render``. ``reference = "gold"`` is the Marschner–Lobb gold standard
(:mod:`mi_opacorr.gold`) along each cell's camera rays, so it only makes sense for
Marschner–Lobb scenes. References are computed once per distinct set of rays (gold) or of
reference parameters (a table).

The ``ray`` backend renders cells in Ray tasks (``ray.init(address=ray_address)``; the
default starts a local instance, ``ray_address = "auto"`` joins a running cluster, whose
nodes need this package and the scene files at the same paths); the driver computes the
metrics and writes the images as tasks finish, so resume works the same. Its timings come
from whichever worker ran the cell, so ``timing = "interleaved"`` is refused there.

:func:`run` takes a file or the same structure as a dict (``base`` folder for relative
paths; there ``reference`` may also be a precomputed intensity array), which is how the
scripts in ``scripts/`` sweep; :func:`read_metrics` reads the table.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import itertools
import statistics
import time
from pathlib import Path

import mitsuba as mi
import numpy as np
import tomllib

from . import scenefiles
from .gold import GOLD_SUBSTEPS, gold_intensity
from .outputs import read_exr_channel, write_render
from .registration import set_variant
from .scenes import camera_rays
from .timing import time_interleaved, timed_render

#: Peak value for PSNR: intensities live on [0, 1].
PSNR_PEAK = 1.0

#: Keys of a cell that are render arguments, not scene parameters.
RENDER_KEYS = ("spp",)

TIMINGS = ("warm", "interleaved")
BACKENDS = ("local", "ray")
SWEEP_KEYS = {"name", "scenes", "reference", "timing", "repeats", "backend", "ray_address"}
DEFAULT_REPEATS = 3


class SweepError(ValueError):
    """A bad experiment file: reported by the CLI as one line."""


def load_experiment(path: Path) -> dict:
    try:
        spec = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"experiment file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: invalid TOML ({e})") from None
    return validate(spec, str(path))


def validate(spec: dict, where: str = "experiment") -> dict:
    sweep = spec.get("sweep", {})
    if not sweep.get("scenes"):
        raise SweepError(f"{where}: [sweep] needs scenes = [\"scene.xml\", ...]")
    unknown = set(spec) - {"sweep", "fixed", "parameters", "cells"}
    if unknown:
        raise SweepError(f"{where}: unknown table [{sorted(unknown)[0]}]; allowed: sweep, "
                         "fixed, parameters, cells")
    unknown = set(sweep) - SWEEP_KEYS
    if unknown:
        raise SweepError(f"{where}: unknown key sweep.{sorted(unknown)[0]}; allowed: "
                         + ", ".join(sorted(SWEEP_KEYS)))
    for name, values in spec.get("parameters", {}).items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where}: parameters.{name} must be a non-empty list")
    if not all(isinstance(c, dict) for c in spec.get("cells", [])):
        raise SweepError(f"{where}: cells must be an array of tables ([[cells]])")
    if sweep.get("timing", "warm") not in TIMINGS:
        raise SweepError(f"{where}: sweep.timing must be one of {', '.join(TIMINGS)}, got "
                         f"{sweep['timing']!r}")
    if sweep.get("backend", "local") not in BACKENDS:
        raise SweepError(f"{where}: sweep.backend must be one of {', '.join(BACKENDS)}, got "
                         f"{sweep['backend']!r}")
    repeats = sweep.get("repeats", DEFAULT_REPEATS)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise SweepError(f"{where}: sweep.repeats must be an integer >= 1, got {repeats!r}")
    return spec


def cells(spec: dict) -> list[dict]:
    """Every combination of the parameter grid (in file order), then the extra cells, each
    over the fixed values."""
    grid = spec.get("parameters", {})
    names = list(grid)
    fixed = spec.get("fixed", {})
    product = [{**fixed, **dict(zip(names, combo, strict=True))}
               for combo in itertools.product(*(grid[n] for n in names))] if grid else []
    extra = [{**fixed, **c} for c in spec.get("cells", [])]
    return product + extra if (product or extra) else [dict(fixed)]


def cell_id(scene: Path, params: dict) -> str:
    parts = [scene.stem] + [f"{k}-{params[k]}" for k in sorted(params)]
    return "_".join(str(p).replace("/", "-").replace(" ", "") for p in parts)


def load_scene(scene_file: Path, params: dict):
    """One cell's scene (its render keys left out), errors named by the cell."""
    scene_params = {k: v for k, v in params.items() if k not in RENDER_KEYS}
    try:
        return scenefiles.load_scene(scene_file, scene_params, cell_id(scene_file, params))
    except scenefiles.SceneError as e:
        raise SweepError(str(e)) from None


class References:
    """Reference intensity per cell, computed once per distinct rays (gold) or parameters."""

    def __init__(self, spec: dict, base: Path) -> None:
        self.base = base
        self.reference = spec["sweep"].get("reference", "gold")
        self.cache: dict = {}

    def __call__(self, scene_file: Path, params: dict, scene=None) -> np.ndarray | None:
        reference = self.reference
        if isinstance(reference, np.ndarray):  # Python API: a precomputed image
            return reference
        if isinstance(reference, str) and reference == "none":  # timing-only sweeps
            return None
        if isinstance(reference, str) and reference == "gold":
            scene = scene or load_scene(scene_file, params)
            origins, directions, shape = camera_rays(scene)
            unit_step = scene.integrator().unit_step
            key = hashlib.sha1(origins.tobytes() + directions.tobytes()
                               + np.float64(unit_step).tobytes()).hexdigest()
            if key not in self.cache:
                gold, _ = gold_intensity(origins, directions, unit_step=unit_step,
                                         substeps=GOLD_SUBSTEPS)
                self.cache[key] = gold.reshape(shape)
            return self.cache[key]
        if isinstance(reference, dict):
            merged = {**params, **reference}
            key = (scene_file, tuple(sorted((k, str(v)) for k, v in merged.items())))
            if key not in self.cache:
                ref_scene = load_scene(scene_file, merged)
                image = mi.render(ref_scene, spp=int(merged.get("spp", 0)))
                self.cache[key] = np.asarray(image)[..., 0].astype(np.float64)
            return self.cache[key]
        path = (self.base / reference) if not Path(reference).is_absolute() else Path(reference)
        if not path.is_file():
            raise SweepError(f"reference image not found: {path}")
        if path not in self.cache:
            self.cache[path] = read_exr_channel(path, "R")
        return self.cache[path]


@dataclasses.dataclass
class Result:
    """One rendered cell: its image and timings (``scene`` is None for Ray cells)."""

    scene_file: Path
    params: dict
    scene: object
    image: np.ndarray
    walls: list
    kernels: list
    compile_s: float


def _render_cell(variant: str, scene_file: str, params: dict, repeats: int) -> tuple:
    """One cell in a fresh process (Ray task): ``(image, wall times, kernel times,
    compile s)``."""
    set_variant(variant)  # the worker's own process: register opacorr for the variant
    scene = load_scene(Path(scene_file), params)
    spp = int(params.get("spp", 0))
    _, _, _, compile_s = timed_render(scene, spp)
    walls, kernels, image = [], [], None
    for _ in range(repeats):
        image, wall, kernel, _ = timed_render(scene, spp)
        walls.append(wall)
        kernels.append(kernel)
    return image, walls, kernels, compile_s


def read_metrics(folder: Path) -> list[dict]:
    with open(Path(folder) / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def run(experiment: Path | dict, out: Path | None = None, log=print,
        backend: str | None = None, base: Path | None = None) -> Path:
    """Render every cell of ``experiment`` (a TOML file, or its content as a dict with
    relative paths taken from ``base``); returns the output folder."""
    spec, base, name = _read_spec(experiment, base)
    settings = spec["sweep"]
    backend = backend or settings.get("backend", "local")
    if backend not in BACKENDS:
        raise SweepError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    timing = settings.get("timing", "warm")
    repeats = settings.get("repeats", DEFAULT_REPEATS) if timing == "interleaved" else 1
    if backend == "ray" and timing == "interleaved":
        raise SweepError("timing = 'interleaved' needs backend 'local' (Ray workers' timings "
                         "are not side by side)")
    folder = (out or base / "sweeps") / name
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SweepError(f"cannot write to {folder}: {e}") from None
    all_cells = _checked_cells(spec, base)
    metrics = folder / "metrics.csv"
    done = {row["cell"] for row in read_metrics(folder)} if metrics.exists() else set()
    todo = [(s, c) for s, c in all_cells
            if not (cell_id(s, c) in done and (folder / f"{cell_id(s, c)}.exr").exists())]
    log(f"sweep {name}: {len(all_cells)} cells, {len(all_cells) - len(todo)} already done"
        f" ({backend}, {timing} timing)")
    if backend == "ray":
        results = _ray_results(settings, todo, repeats)
    else:
        results = _local_results(todo, timing, repeats)
    fieldnames = ["cell", "scene", *sorted({k for _, c in all_cells for k in c}), *METRICS]
    _write_metrics(metrics, fieldnames, results, References(spec, base), folder, len(todo), log)
    return folder


#: Columns of metrics.csv after the cell's parameters.
METRICS = ("time_s", "time_min_s", "time_max_s", "kernel_s", "compile_s", "mean_intensity",
           "mean_abs_error", "max_abs_error", "psnr_db")


def _read_spec(experiment: Path | dict, base: Path | None) -> tuple[dict, Path, str]:
    if isinstance(experiment, dict):
        spec = validate(experiment)
        return spec, Path(base or "."), spec["sweep"].get("name", "sweep")
    spec = load_experiment(experiment)
    return spec, experiment.parent, spec["sweep"].get("name", experiment.stem)


def _checked_cells(spec: dict, base: Path) -> list[tuple[Path, dict]]:
    """Every (scene file, cell), the files present and declaring what the cells set."""
    settings = spec["sweep"]
    all_cells = [(base / s, c) for s in settings["scenes"] for c in cells(spec)]
    for scene_file, _ in all_cells:
        if not scene_file.is_file():
            raise SweepError(f"scene file not found: {scene_file}")
    used = {k for _, c in all_cells for k in c}
    if isinstance(settings.get("reference"), dict):
        used |= set(settings["reference"])
    for scene_file in {s for s, _ in all_cells}:
        try:
            scenefiles.check_declared(scene_file, used, RENDER_KEYS)
        except scenefiles.SceneError as e:
            raise SweepError(str(e)) from None
    return all_cells


def _local_results(todo: list, timing: str, repeats: int):
    """Cells rendered in this process, as they finish."""
    if timing == "interleaved":
        scenes = {i: load_scene(s, c) for i, (s, c) in enumerate(todo)}
        spp = {i: int(c.get("spp", 0)) for i, (_, c) in enumerate(todo)}
        timings = time_interleaved(scenes, repeats, spp)
        for i, (s, c) in enumerate(todo):
            t = timings[i]
            yield Result(s, c, scenes[i], t["image"], t["wall"], t["kernel"], t["compile"])
        return
    for s, c in todo:
        scene = load_scene(s, c)
        spp = int(c.get("spp", 0))
        _, _, _, compile_s = timed_render(scene, spp)  # compiles (or loads cached)
        image, wall, kernel, _ = timed_render(scene, spp)  # warm
        yield Result(s, c, scene, image, [wall], [kernel], compile_s)


def _write_metrics(metrics: Path, fieldnames: list, results, references, folder: Path,
                   count: int, log) -> None:
    """Append one row per finished cell (flushed at once, so an interrupted sweep resumes)."""
    new_file = not metrics.exists()
    start = time.perf_counter()
    with open(metrics, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames, restval="")
        if new_file:
            writer.writeheader()
        for i, r in enumerate(results):
            cell = cell_id(r.scene_file, r.params)
            write_render(r.image, folder / f"{cell}.exr")
            intensity = np.asarray(r.image)[..., 0].astype(np.float64)
            wall = statistics.median(r.walls)
            row = {"cell": cell, "scene": r.scene_file.name, **r.params,
                   "time_s": f"{wall:.5f}", "time_min_s": f"{min(r.walls):.5f}",
                   "time_max_s": f"{max(r.walls):.5f}",
                   "kernel_s": f"{statistics.median(r.kernels):.5f}",
                   "compile_s": f"{r.compile_s:.4f}", "mean_intensity": f"{intensity.mean():.9g}"}
            reference = references(r.scene_file, r.params, r.scene)
            if reference is not None:
                row.update(error_metrics(intensity, reference))
            writer.writerow(row)
            f.flush()
            eta = (time.perf_counter() - start) / (i + 1) * (count - i - 1)
            log(f"[{i + 1}/{count}] {cell}: {wall * 1e3:.1f} ms, "
                f"error {row.get('mean_abs_error', '-')}  (ETA {eta:.0f} s)")


def error_metrics(intensity: np.ndarray, reference: np.ndarray) -> dict[str, str]:
    """Mean and max absolute error and PSNR of an intensity image against a reference."""
    err = np.abs(intensity - reference)
    mse = float((err ** 2).mean())
    return {"mean_abs_error": f"{err.mean():.6g}", "max_abs_error": f"{err.max():.6g}",
            "psnr_db": f"{10 * np.log10(PSNR_PEAK ** 2 / mse):.3f}" if mse > 0 else "inf"}


def _ray_results(settings: dict, todo: list, repeats: int):
    """Cells as Ray tasks, yielded as they complete."""
    try:
        import ray
    except ImportError:
        raise SweepError("backend 'ray' needs Ray: pip install 'ray[default]' (or "
                         "pip install -e .[distributed])") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=settings.get("ray_address"), include_dashboard=False,
                 log_to_driver=False)
    try:
        task = ray.remote(_render_cell)
        variant = mi.variant()
        pending = {task.remote(variant, str(s), c, repeats): (s, c) for s, c in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            s, c = pending.pop(ready[0])
            try:
                image, walls, kernels, compile_s = ray.get(ready[0])
            except ray.exceptions.RayTaskError as e:
                cause = e.cause if isinstance(getattr(e, "cause", None), Exception) else e
                raise SweepError(f"{cell_id(s, c)}: {cause}") from None
            yield Result(s, c, None, image, walls, kernels, compile_s)
    finally:
        if started:
            ray.shutdown()
