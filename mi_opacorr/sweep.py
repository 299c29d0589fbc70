"""Declarative scene-file experiments: ``mi-opacorr sweep EXPERIMENT.toml``.

An experiment file names scene files, a grid of scene parameters (their ``<default>``s) and a
reference; every combination is rendered, its image written as EXR, and one row per cell
appended to ``metrics.csv`` (parameters, render time with compile time apart, mean/max
absolute error and PSNR of the intensity against the reference). A rerun skips the cells
already in ``metrics.csv`` whose image exists, so an interrupted sweep resumes.

Example::

    [sweep]
    name = "fig7"                            # output folder: <out>/<name>
    scenes = ["scenes/marschner_lobb.xml"]   # relative to the experiment file
    reference = "gold"                       # "gold" (analytic ML), an EXR path, or a table
                                             # of scene parameters to render the reference
    [fixed]
    resolution = 64
    termination_threshold = 1

    [parameters]
    correction = ["none", "lacroute", "newman"]
    oversampling = [1, 5]

``reference = "gold"`` is the Marschner–Lobb gold standard (:mod:`mi_opacorr.gold`) along the
scene's camera rays, so it only makes sense for Marschner–Lobb scenes.
"""

from __future__ import annotations

import csv
import itertools
import time
from pathlib import Path

import numpy as np
import tomllib

#: Peak value for PSNR: intensities live on [0, 1].
PSNR_PEAK = 1.0

#: Substeps per unit step of the gold standard (see scripts/gold_convergence.py).
GOLD_SUBSTEPS = 32


class SweepError(ValueError):
    """A bad experiment file: reported by the CLI as one line."""


def load_experiment(path: Path) -> dict:
    try:
        spec = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"experiment file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: invalid TOML ({e})") from None
    sweep = spec.get("sweep", {})
    if not sweep.get("scenes"):
        raise SweepError(f"{path}: [sweep] needs scenes = [\"scene.xml\", ...]")
    unknown = set(spec) - {"sweep", "fixed", "parameters"}
    if unknown:
        raise SweepError(f"{path}: unknown table [{sorted(unknown)[0]}]; allowed: sweep, "
                         "fixed, parameters")
    for name, values in spec.get("parameters", {}).items():
        if not isinstance(values, list) or not values:
            raise SweepError(f"{path}: parameters.{name} must be a non-empty list")
    return spec


def cells(spec: dict) -> list[dict]:
    """Every combination of the parameter grid (in file order), with the fixed values."""
    grid = spec.get("parameters", {})
    names = list(grid)
    return [{**spec.get("fixed", {}), **dict(zip(names, combo, strict=True))}
            for combo in itertools.product(*(grid[n] for n in names))]


def cell_id(scene: Path, params: dict) -> str:
    parts = [scene.stem] + [f"{k}-{params[k]}" for k in sorted(params)]
    return "_".join(str(p).replace("/", "-").replace(" ", "") for p in parts)


def reference_image(mi, spec: dict, scene_file: Path, fixed: dict, base: Path) -> np.ndarray:
    from .experiment import read_exr_channel
    from .gold import gold_intensity
    from .scenes import camera_rays

    reference = spec["sweep"].get("reference", "gold")
    if reference == "gold":
        scene = mi.load_file(str(scene_file), **as_strings(fixed))
        origins, directions, shape = camera_rays(scene)
        gold, _ = gold_intensity(origins, directions, unit_step=scene.integrator().unit_step,
                                 substeps=GOLD_SUBSTEPS)
        return gold.reshape(shape)
    if isinstance(reference, dict):
        scene = mi.load_file(str(scene_file), **as_strings({**fixed, **reference}))
        return np.asarray(mi.render(scene))[..., 0].astype(np.float64)
    path = (base / reference) if not Path(reference).is_absolute() else Path(reference)
    if not path.is_file():
        raise SweepError(f"reference image not found: {path}")
    return read_exr_channel(path, "R")


def as_strings(params: dict) -> dict:
    """Scene-file parameters as Mitsuba expects them (``load_file`` substitutes strings)."""
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in params.items()}


def run(experiment: Path, out: Path | None = None, log=print) -> Path:
    """Render every cell of ``experiment``; returns the output folder."""
    import drjit as dr
    import mitsuba as mi

    from .cli import one_line, scene_defaults, write_outputs
    from .experiment import timed_render

    spec = load_experiment(experiment)
    base = experiment.parent
    name = spec["sweep"].get("name", experiment.stem)
    folder = (out or base / "sweeps") / name
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SweepError(f"cannot write to {folder}: {e}") from None
    metrics = folder / "metrics.csv"
    done = set()
    if metrics.exists():
        with open(metrics, newline="") as f:
            done = {row["cell"] for row in csv.DictReader(f)}
    all_cells = [(base / s, c) for s in spec["sweep"]["scenes"] for c in cells(spec)]
    for scene_file, _ in all_cells:
        if not scene_file.is_file():
            raise SweepError(f"scene file not found: {scene_file}")
    for scene_file in {s for s, _ in all_cells}:
        declared = set(scene_defaults(scene_file))
        used = set(spec.get("fixed", {})) | set(spec.get("parameters", {}))
        if used - declared:
            raise SweepError(f"{scene_file.name} declares no parameter "
                             f"{sorted(used - declared)[0]!r}; declared: "
                             f"{', '.join(sorted(declared))}")
    todo = [(s, c) for s, c in all_cells
            if not (cell_id(s, c) in done and (folder / f"{cell_id(s, c)}.exr").exists())]
    log(f"sweep {name}: {len(all_cells)} cells, {len(all_cells) - len(todo)} already done")
    references: dict[Path, np.ndarray] = {}
    fieldnames = ["cell", "scene", *sorted({k for _, c in all_cells for k in c}),
                  "time_s", "compile_s", "mean_abs_error", "max_abs_error", "psnr_db"]
    new_file = not metrics.exists()
    start = time.perf_counter()
    with open(metrics, "a", newline="") as f, dr.scoped_set_flag(dr.JitFlag.KernelHistory,
                                                                  True):
        writer = csv.DictWriter(f, fieldnames=fieldnames)
        if new_file:
            writer.writeheader()
        for i, (scene_file, params) in enumerate(todo):
            if scene_file not in references:
                references[scene_file] = reference_image(mi, spec, scene_file,
                                                         spec.get("fixed", {}), base)
            try:
                scene = mi.load_file(str(scene_file), **as_strings(params))
            except (RuntimeError, ValueError) as e:
                raise SweepError(f"{cell_id(scene_file, params)}: {one_line(str(e))}") from None
            _, _, _, compile_s = timed_render(scene)  # compiles (or loads the cached kernel)
            image, wall, _, _ = timed_render(scene)  # warm
            write_outputs(mi, image, folder / f"{cell_id(scene_file, params)}.exr", None)
            err = np.abs(image[..., 0].astype(np.float64) - references[scene_file])
            mse = float((err ** 2).mean())
            writer.writerow({"cell": cell_id(scene_file, params), "scene": scene_file.name,
                             **params, "time_s": f"{wall:.5f}", "compile_s": f"{compile_s:.4f}",
                             "mean_abs_error": f"{err.mean():.6g}",
                             "max_abs_error": f"{err.max():.6g}",
                             "psnr_db": f"{10 * np.log10(PSNR_PEAK ** 2 / mse):.3f}"
                             if mse > 0 else "inf"})
            f.flush()
            elapsed = time.perf_counter() - start
            eta = elapsed / (i + 1) * (len(todo) - i - 1)
            log(f"[{i + 1}/{len(todo)}] {cell_id(scene_file, params)}: {wall * 1e3:.1f} ms, "
                f"error {err.mean():.4g}  (ETA {eta:.0f} s)")
    return folder
