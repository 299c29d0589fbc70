"""Lee & Newman, Sec. 4.4: the error of the quadratic fit, |p_fit - p_exact|, over the voxels
visited when ray casting, at 5x on the paper's 120x120x34 lobster (``lobster_small``, its
setting) and as a function of N = 2..20 on it, the full 301x324x56 lobster, the engine and
Marschner–Lobb.

Visited voxels are the unit steps a ray composites before early termination (threshold 0.99,
the default), sampled exactly as the integrator samples them (the float64 reference caster,
``mi_opacorr.twin.march``), on the scene's camera rays at a reduced image size. p_fit and
p_exact come from the plugin's float32 code (``newman_scale``, ``exact_scale``; the latter is
within 1e-6 of the true root). Statistics are over all visited voxels and over the non-empty
ones (some sample > 0; empty voxels have p_fit = p_exact = 0).

Outputs: figures/fit_error.{png,csv,json}.

Usage: python scripts/fit_error.py [--resolution 64] [--data-dir DIR]
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np
from matplotlib.ticker import NullFormatter

from mi_opacorr import harness
from mi_opacorr import twin as reference
from mi_opacorr.corrections import exact_scale, newman_scale
from mi_opacorr.grid import volume_to_local
from mi_opacorr.plots import log_axis
from mi_opacorr.scenes import camera_rays, scene_path
from mi_opacorr.volumes import read_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "fit_error"
#: The paper's Sec. 4.4 data first (its 120x120x34 lobster), then the full lobster.
DATASETS = ("lobster_small", "lobster", "engine", "marschner_lobb")
OVERSAMPLINGS = (2, 3, 4, 5, 6, 8, 10, 12, 16, 20)
PAPER_LOBSTER_5X = {"mean": 0.0031, "std": 0.012, "fraction_above_0.1": 0.0009}
LARGE_ERROR = 0.1


def fit_errors(name: str, n: int, resolution: int) -> np.ndarray:


    scene = mi.load_file(str(scene_path(name)), resolution=resolution, oversampling=n)
    integrator = scene.integrator()
    origins, directions, _ = camera_rays(scene)
    filename = scene_path(name).parent / "generated" / (
        "marschner_lobb_64.vol" if name == "marschner_lobb" else f"{name}.vol")
    grid = reference.Grid(read_vol(filename), volume_to_local(integrator.volume))
    errors, empty = [], []

    def on_voxel(alphas, visited):
        if not visited.any():
            return
        # All rays, not just the visited ones: a fixed width keeps one compiled kernel
        # (narrow arrays can become kernel literals and force a compile per step).
        lanes = [mi.Float(np.asarray(row, np.float32)) for row in alphas]
        p_fit, p_exact = newman_scale(lanes), exact_scale(lanes)
        dr.eval(p_fit, p_exact)
        error = np.abs(np.asarray(p_fit, np.float64) - np.asarray(p_exact, np.float64))
        errors.append(error[visited])
        empty.append(alphas[:, visited].max(axis=0) <= 0.0)

    reference.render_rays(grid, origins, directions, unit_step=integrator.unit_step,
                  max_value=integrator.max_value, correction="newman", oversampling=n,
                  sample_offset=integrator.sample_offset,
                  termination_threshold=integrator.termination_threshold, on_voxel=on_voxel)
    return np.concatenate(errors), np.concatenate(empty)


def statistics(errors: np.ndarray) -> dict:
    return {"voxels": int(errors.size), "mean": float(errors.mean()),
            "std": float(errors.std()), "max": float(errors.max()),
            "fraction_above_0.1": float((errors > LARGE_ERROR).mean())}


def plot(rows: list[dict], path) -> None:


    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    for name in DATASETS:
        sub = [r for r in rows if r["dataset"] == name and r["voxels_kind"] == "non-empty"]
        n = [int(r["oversampling"]) for r in sub]
        axes[0].loglog(n, [float(r["mean"]) for r in sub], "o-", label=name)
        axes[1].semilogx(n, [100 * float(r["fraction_above_0.1"]) for r in sub], "o-",
                         label=name)
    axes[0].plot([5], [PAPER_LOBSTER_5X["mean"]], "k*", ms=10,
                 label="paper (lobster 120x120x34, 5x)")
    axes[0].set_ylabel("mean |p_fit - p_exact|")
    axes[1].set_ylabel("% of voxels with error > 0.1")
    log_axis(axes[0], "y")
    shown = sorted({int(r["oversampling"]) for r in rows})
    for ax in axes:
        ax.set_xticks(shown, [str(n) for n in shown])
        ax.minorticks_off() if ax is axes[1] else ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("oversampling N")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=64)
    parser.add_argument("--data-dir", default=None)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    make = [sys.executable, str(Path(__file__).with_name("make_volumes.py")), *DATASETS]
    if args.data_dir:
        make += ["--data-dir", args.data_dir]
    if subprocess.run(make, stdout=subprocess.DEVNULL).returncode:
        sys.exit(2)
    rows = []
    for name in DATASETS:
        for n in OVERSAMPLINGS:
            errors, empty = fit_errors(name, n, args.resolution)
            for kind, sel in (("all", slice(None)), ("non-empty", ~empty)):
                rows.append({"dataset": name, "oversampling": n, "voxels_kind": kind,
                             **{k: (f"{v:.6g}" if isinstance(v, float) else v)
                                for k, v in statistics(errors[sel]).items()}})
            print(rows[-2], rows[-1], sep="\n", flush=True)
    run.finish(rows, plot=lambda path: plot(rows, path), resolution=args.resolution,
               paper_lobster_5x=PAPER_LOBSTER_5X, termination_threshold=0.99)


if __name__ == "__main__":
    main()
