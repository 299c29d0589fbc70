"""Convergence of the Marschner–Lobb gold standard (mi_opacorr.gold), and its independence of
the density clamp near the sigma singularity (rho = 1 on the back face).

For both views of scenes/marschner_lobb.xml (along -z and the side view), on a 64 x 64 pixel
grid: the mean and max change of the segment quadrature when its step halves (second order:
falls by ~4 per halving) and of the Richardson-extrapolated value; then the gold computed with
clamps rho <= 1 - eps, eps in {1e-3, 1e-6, 1e-9}, against eps = 0.

Outputs: figures/gold_convergence.{png,csv,json}.

Usage: python scripts/gold_convergence.py [--resolution 64]
"""

from __future__ import annotations

import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.gold import GOLD_SUBSTEPS, emission_absorption, gold_intensity
from mi_opacorr.plots import log_axis
from mi_opacorr.scenes import camera_rays, ensure_marschner_lobb, scene_path
from mi_opacorr.volumes import marschner_lobb

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "gold_convergence"
SUBSTEPS = (2, 4, 8, 16, 32, 64, 128)
EPSILONS = (1e-3, 1e-6, 1e-9)
#: Substeps of the gold used by the figure scripts (see fig7_marschner_lobb.py).
VIEWS = {"z": ("0, 0, 3", "0, 1, 0"), "side": ("0, -3, 0", "0, 0, 1")}


def compute(resolution: int) -> tuple[list[dict], list[dict]]:


    ensure_marschner_lobb()
    rows, eps_rows = [], []
    for view, (origin, up) in VIEWS.items():
        scene = mi.load_file(str(scene_path("marschner_lobb")), resolution=resolution,
                             origin=origin, up=up)
        o, d, _ = camera_rays(scene)
        u = scene.integrator().unit_step
        runs = {m: emission_absorption(marschner_lobb, o, d, unit_step=u, substeps=m)[0]
                for m in SUBSTEPS}
        best = runs[SUBSTEPS[-1]] + (runs[SUBSTEPS[-1]] - runs[SUBSTEPS[-2]]) / 3.0
        for coarse, fine in zip(SUBSTEPS[:-1], SUBSTEPS[1:], strict=True):
            change = np.abs(runs[fine] - runs[coarse])
            richardson = runs[fine] + (runs[fine] - runs[coarse]) / 3.0
            rows.append({"view": view, "substeps": fine,
                         "mean_change": f"{change.mean():.3e}",
                         "max_change": f"{change.max():.3e}",
                         "richardson_mean_error": f"{np.abs(richardson - best).mean():.3e}",
                         "richardson_max_error": f"{np.abs(richardson - best).max():.3e}"})
        gold0, _ = gold_intensity(o, d, unit_step=u, substeps=GOLD_SUBSTEPS)
        for eps in EPSILONS:
            gold_eps, _ = gold_intensity(o, d, unit_step=u, substeps=GOLD_SUBSTEPS, eps=eps)
            diff = np.abs(gold_eps - gold0)
            eps_rows.append({"view": view, "eps": eps, "mean_diff": f"{diff.mean():.3e}",
                             "max_diff": f"{diff.max():.3e}"})
    return rows, eps_rows


def plot(rows: list[dict], path) -> None:


    fig, ax = plt.subplots(figsize=(5, 3.6))
    for view in VIEWS:
        sub = [r for r in rows if r["view"] == view]
        m = np.array([int(r["substeps"]) for r in sub])
        ax.loglog(m, [float(r["mean_change"]) for r in sub], "o-", label=f"{view}: |I_2h - I_h|")
        # the Richardson error is measured against the finest level: not shown against itself
        ax.loglog(m[:-1], [float(r["richardson_mean_error"]) for r in sub[:-1]], "s--",
                  label=f"{view}: Richardson error")
    ax.loglog(m, 1e-4 * (m / m[0]) ** -2.0, "k:", label="h^2")
    log_axis(ax, "y")
    ax.set_xticks(m, [str(v) for v in m])
    ax.minorticks_off()
    ax.set_xlabel("segments per unit step")
    ax.set_ylabel("mean |change| of gold intensity")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--resolution", type=int,
                                                                default=64))
    rows, eps_rows = compute(run.args.resolution)
    run.finish(rows, plot=lambda path: plot(rows, path), resolution=run.args.resolution,
               gold_substeps=GOLD_SUBSTEPS, clamp_independence=eps_rows)
    for r in rows + eps_rows:
        print(r)


if __name__ == "__main__":
    main()
