"""Lee & Newman, Sec. 4.4: which protocol gives the paper's fit-error numbers?

The paper reports, for "one ray-casting" of the 120x120x34 lobster at 5x, mean
|p_fit - p_exact| 0.0031, standard deviation 0.012 and 0.09 % of the fitting errors above 0.1,
without saying how the rays were laid out or which voxels were counted. This script measures
the statistic under every combination of

- ray layout: the ``lobster_small`` scene's orthographic top view at 64², 128², 256², 512²
  pixels (trilinear samples along camera rays), or one ray through every voxel column along z,
  y or x, or all three axes pooled (image = the volume's face; at the default sample offset the
  N samples of a voxel are then linear between its two slices);
- early termination: on at the scenes' 0.99, on at 0.95, or off;
- which voxels are counted: every unit step a ray composites (empty ones included), those
  with some sample > 0, or those whose unit sample a_1 > 0 (the fit's p is 0 = exact below);

with M = 255 (the data maximum of this lobster is 255 too, so M = max is the same protocol),
and opacities below 1e-9 (float64 rounding of the sample positions) flushed to 0.
One CSV row per protocol at N = 5, then N = 2..20 for the protocol nearest to the paper
(distance: the largest of the three relative differences). p_fit and p_exact are the float64
twin's (``mi_opacorr.twin.corrections``: the quadratic through p = 0, 1/2, 1 and the bisected
root); float32 moves them by < 1e-6, far below the differences between protocols.

Outputs: figures/fit_error_protocols.{png,csv,json}.

Usage: python scripts/fit_error_protocols.py [--data-dir DIR]
"""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import matplotlib
import mitsuba as mi
import numpy as np
from fit_error import LARGE_ERROR, PAPER_LOBSTER_5X

from mi_opacorr import harness, twin
from mi_opacorr.grid import volume_to_local
from mi_opacorr.plots import log_axis
from mi_opacorr.scenes import camera_rays, scene_path
from mi_opacorr.twin.corrections import newman_scale, newman_scale_exact
from mi_opacorr.volumes import read_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "fit_error_protocols"
DATASET = "lobster_small"
#: Lee & Newman, Sec. 4.4, the 120x120x34 lobster at 5x ("one ray-casting"), and its
#: threshold for a "large" fitting error: fit_error.py's.
PAPER = PAPER_LOBSTER_5X
PAPER_OVERSAMPLING = 5
CAMERA_SIZES = (64, 128, 256, 512)
AXES = ("z", "y", "x")
TERMINATIONS = {"0.99": 0.99, "0.95": 0.95, "off": 1.0}
COUNTED = ("visited", "non-empty", "a1>0")
OVERSAMPLINGS = (2, 3, 4, 5, 6, 8, 10, 12, 16, 20)
MAX_VALUE = 255.0  # Eq 7's M: 8-bit data (and this lobster's maximum)
#: Opacities below this are rounding noise, flushed to 0: float64 sample positions carry a
#: ~1e-16 relative error that leaks ~1e-16 of a neighbour's value into a zero voxel, where
#: the fit's F(p) cancels to nothing (p_fit - p_exact of order 0.1 at N = 2, where the fit is
#: exact). A real non-zero sample of 8-bit data is far above it; the paper's integer data
#: have exact zeros there.
ROUNDING_FLOOR = 1e-9


def voxel_errors(grid, origins, directions, unit_step: float, n: int, threshold: float
                 ) -> dict[str, np.ndarray]:
    """|p_fit - p_exact| of every voxel the rays composite, split by which are counted."""
    errors, nonempty, unit_nonzero = [], [], []

    def on_voxel(alphas, visited):
        a = alphas[:, visited]
        a = np.where(a < ROUNDING_FLOOR, 0.0, a)
        if a.size:
            errors.append(np.abs(newman_scale(a) - newman_scale_exact(a)))
            nonempty.append(a.max(axis=0) > 0.0)
            unit_nonzero.append(a[0] > 0.0)

    twin.render_rays(grid, origins, directions, unit_step=unit_step, max_value=MAX_VALUE,
                     correction="newman", oversampling=n, termination_threshold=threshold,
                     on_voxel=on_voxel)
    e = np.concatenate(errors)
    return {"visited": e, "non-empty": e[np.concatenate(nonempty)],
            "a1>0": e[np.concatenate(unit_nonzero)]}


def camera_layout(size: int):
    """The scene's top view at ``size``² pixels: (grid, origins, directions, unit_step)."""
    scene = mi.load_file(str(scene_path(DATASET)), resolution=size)
    integrator = scene.integrator()
    origins, directions, _ = camera_rays(scene)
    data = read_vol(scene_path(DATASET).parent / "generated" / f"{DATASET}.vol")
    return twin.Grid(data, volume_to_local(integrator.volume)), origins, directions, \
        integrator.unit_step


def column_layout(data: np.ndarray, axis: str):
    """One ray through every voxel column along ``axis`` (front to back, increasing index),
    in the grid's local unit cube (world = local: only voxel positions matter on axis rays)."""
    grid = twin.Grid(data, np.eye(4))
    k = "xyz".index(axis)
    res = np.array(data.shape[::-1])
    others = [i for i in range(3) if i != k]
    u, v = np.meshgrid(*[(np.arange(res[i]) + 0.5) / res[i] for i in others], indexing="ij")
    origins = np.zeros(u.shape + (3,))
    origins[..., others[0]], origins[..., others[1]], origins[..., k] = u, v, -1.0
    directions = np.zeros_like(origins)
    directions[..., k] = 1.0
    return grid, origins.reshape(-1, 3), directions.reshape(-1, 3), 1.0 / res[k]


def layouts(data: np.ndarray) -> dict[str, list]:
    """Every ray layout: a name -> the layouts pooled under it."""
    out = {f"camera {s}x{s}": [camera_layout(s)] for s in CAMERA_SIZES}
    columns = {axis: column_layout(data, axis) for axis in AXES}
    out.update({f"columns {axis}": [columns[axis]] for axis in AXES})
    out["columns x+y+z"] = list(columns.values())
    return out


def statistics(errors: np.ndarray) -> dict:
    return {"voxels": int(errors.size), "mean": float(errors.mean()),
            "std": float(errors.std()), "fraction_above_0.1": float((errors > LARGE_ERROR).mean())}


def distance_to_paper(row: dict) -> float:
    """The largest relative difference of the three statistics from the paper's."""
    return max(abs(float(row[k]) / v - 1.0) for k, v in PAPER.items())


def protocol_rows(pools: dict, n: int, terminations: dict, counted=COUNTED) -> list[dict]:
    rows = []
    for (layout, parts), (term, threshold) in itertools.product(pools.items(),
                                                                terminations.items()):
        split = [voxel_errors(*part[:3], part[3], n, threshold) for part in parts]
        for kind in counted:
            stats = statistics(np.concatenate([s[kind] for s in split]))
            row = {"layout": layout, "termination": term, "counted": kind, "oversampling": n,
                   **{k: f"{v:.6g}" if isinstance(v, float) else v for k, v in stats.items()}}
            row["distance_to_paper"] = f"{distance_to_paper(row):.4g}"
            rows.append(row)
            print(row, flush=True)
    return rows


def plot(rows: list[dict], chosen: dict, path) -> None:
    at_paper = [r for r in rows if int(r["oversampling"]) == PAPER_OVERSAMPLING]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True)
    markers = {"visited": "o", "non-empty": "s", "a1>0": "^"}
    colors = {t: c for t, c in zip(TERMINATIONS, ("C0", "C1", "C2"), strict=True)}
    for r in at_paper:
        axes[0].plot(float(r["mean"]), 100 * float(r["fraction_above_0.1"]),
                     markers[r["counted"]], color=colors[r["termination"]], alpha=0.7, ms=5)
    axes[0].plot(PAPER["mean"], 100 * PAPER["fraction_above_0.1"], "k*", ms=14, label="paper")
    for kind, m in markers.items():
        axes[0].plot([], [], m, color="gray", label=f"counted: {kind}")
    for term, c in colors.items():
        axes[0].plot([], [], "o", color=c, label=f"termination {term}")
    axes[0].set_xscale("log")
    log_axis(axes[0], "x")
    axes[0].set_xlabel("mean |p_fit - p_exact| at 5x")
    axes[0].set_ylabel("% of voxels with error > 0.1")
    axes[0].set_title("every protocol (lobster 120x120x34, N = 5)", fontsize=9)
    axes[0].legend(fontsize=7)
    sub = [r for r in rows if all(r[k] == chosen[k] for k in ("layout", "termination",
                                                               "counted"))]
    sub.sort(key=lambda r: int(r["oversampling"]))
    n = [int(r["oversampling"]) for r in sub]
    axes[1].loglog(n, [float(r["mean"]) for r in sub], "o-", label="mean")
    axes[1].loglog(n, [float(r["std"]) for r in sub], "s-", label="std")
    axes[1].plot([PAPER_OVERSAMPLING] * 2, [PAPER["mean"], PAPER["std"]], "k*", ms=10,
                 label="paper")
    axes[1].set_xticks(n, [str(v) for v in n])
    axes[1].minorticks_off()
    log_axis(axes[1], "y")
    axes[1].set_xlabel("oversampling N")
    axes[1].set_title(f"closest: {chosen['layout']}, termination {chosen['termination']}, "
                      f"{chosen['counted']}", fontsize=9)
    axes[1].legend(fontsize=7)
    fig.savefig(path, dpi=120)


def configure(parser) -> None:
    parser.add_argument("--data-dir", default=None)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    make = [sys.executable, str(Path(__file__).with_name("make_volumes.py")), DATASET]
    if run.args.data_dir:
        make += ["--data-dir", run.args.data_dir]
    if subprocess.run(make, stdout=subprocess.DEVNULL).returncode:
        sys.exit(2)
    data = read_vol(scene_path(DATASET).parent / "generated" / f"{DATASET}.vol")
    pools = layouts(data)
    rows = protocol_rows(pools, PAPER_OVERSAMPLING, TERMINATIONS)
    chosen = min(rows, key=distance_to_paper)
    for n in OVERSAMPLINGS:
        if n != PAPER_OVERSAMPLING:
            rows += protocol_rows({chosen["layout"]: pools[chosen["layout"]]}, n,
                                  {chosen["termination"]: TERMINATIONS[chosen["termination"]]},
                                  counted=(chosen["counted"],))
    run.finish(rows, plot=lambda path: plot(rows, chosen, path), paper_lobster_5x=PAPER,
               closest={k: chosen[k] for k in ("layout", "termination", "counted",
                                                "distance_to_paper")})


if __name__ == "__main__":
    main()
