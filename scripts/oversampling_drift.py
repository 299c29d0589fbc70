"""Oversampling invariance: how much the image mean drifts from N = 1 to N = 20.

A semi-transparent gray transfer function (opacity and colour scaled by 0.02: ``max_value``
= data maximum / 0.02) on Marschner–Lobb (256^2) and the engine (256^2), early termination
off, float32; for every correction mode and N in {1, 2, 3, 5, 10, 20}: the relative change of
the image mean from the N = 1 render, in percent, for unit samples on voxel centres
(sample_offset 0.5, default) and at the start of each unit step (0). Users check this first:
a corrected oversampled render should not get darker or brighter as N changes.

Outputs: figures/oversampling_drift.{png,csv,json}.

Usage: python scripts/oversampling_drift.py [--resolution 256]
"""

from __future__ import annotations

import matplotlib

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.scenes import ensure_marschner_lobb, scene_path
from mi_opacorr.volumes import EIGHT_BIT_MAX

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "oversampling_drift"
MODES = CORRECTIONS
OVERSAMPLINGS = (1, 2, 3, 5, 10, 20)
OPACITY_SCALE = 0.02
DATA_MAX = {"marschner_lobb": EIGHT_BIT_MAX, "engine": EIGHT_BIT_MAX}
#: Unit samples on voxel centres (default) and at the start of each unit step.
SAMPLE_OFFSETS = (0.5, 0.0)


def compute(resolution: int) -> list[dict]:
    """One sweep per dataset and offset over modes x N; the drift from each mode's N = 1."""
    ensure_marschner_lobb()
    rows = []
    for name, data_max in DATA_MAX.items():
        for offset in SAMPLE_OFFSETS:
            cells = harness.sweep_rows(
                scene_path(name), {"correction": list(MODES), "oversampling": list(OVERSAMPLINGS)},
                fixed={"resolution": resolution, "termination_threshold": 1,
                       "sample_offset": offset, "max_value": data_max / OPACITY_SCALE},
                repeats=1, timing="warm")
            means = {(c["correction"], int(c["oversampling"])): float(c["mean_intensity"])
                     for c in cells}
            for (mode, n), mean in means.items():
                base = means[mode, 1]
                rows.append({"dataset": name, "sample_offset": offset, "mode": mode,
                             "oversampling": n, "image_mean": f"{mean:.7g}",
                             "drift_percent": f"{100.0 * (mean - base) / base:+.4f}"})
    return rows


#: The drift target of a plain Dr.Jit marcher: image mean within 0.2 % of N = 1.
DRIFT_GOAL_PERCENT = 0.2


def plot(rows, path) -> None:
    names = list(DATA_MAX)
    fig, axes = plt.subplots(len(SAMPLE_OFFSETS), len(names), figsize=(9, 6.4),
                             constrained_layout=True)
    for (i, offset), (j, name) in ((a, b) for a in enumerate(SAMPLE_OFFSETS)
                                   for b in enumerate(names)):
        ax = axes[i, j]
        for k, mode in enumerate(MODES):  # distinct markers and dashes: lacroute and
            sub = [r for r in rows if r["dataset"] == name and r["mode"] == mode  # geometric
                   and r["sample_offset"] == offset]                         # coincide
            ax.plot([r["oversampling"] for r in sub],
                    [float(r["drift_percent"]) for r in sub], marker="os^vD"[k % 5],
                    linestyle=("-", "--", "-.", ":", (0, (5, 1)))[k % 5], ms=7 - k,
                    label=mode, alpha=0.85)
        for sign in (1, -1):
            ax.axhline(sign * DRIFT_GOAL_PERCENT, color="0.3", linestyle="--", lw=0.8,
                       label=f"goal +/-{DRIFT_GOAL_PERCENT} %" if sign > 0 else None)
        ax.set_title(f"{name}, opacity x {OPACITY_SCALE}, sample_offset {offset}", fontsize=8)
        ax.set_xlabel("oversampling N")
        ax.set_ylabel("image mean drift from N = 1 [%]")
        ax.set_yscale("symlog", linthresh=0.01)
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--resolution", type=int,
                                                                default=256))
    rows = compute(run.args.resolution)
    run.finish(rows, plot=lambda path: plot(rows, path), resolution=run.args.resolution,
               opacity_scale=OPACITY_SCALE)
    for r in rows:
        if r["oversampling"] == OVERSAMPLINGS[-1]:
            print(r)


if __name__ == "__main__":
    main()
