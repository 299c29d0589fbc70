"""Lee & Newman, Fig. 4: the paper's example voxel, and the degenerate voxels of the method.

The voxel: unit sample 67.0; 5x samples 67.0, 69.2, 73.4, 78.6, 84.8 (gray transfer function
on 0..255: a = C = v/255). For unit, none, lacroute, newman and exact: the corrected opacity of
each sample, the voxel's resultant opacity and its composited intensity. Then the same for the
degenerate voxels of the per-voxel methods (a_1 = 0 with dense later samples, all-zero,
opaque unit sample, near-one samples), to document their behaviour as a property of the
method.

Outputs: figures/fig4_example_voxel.{png,csv,json}, figures/fig4_example_voxel_degenerate.csv
(named after the run, so docgen finds its JSON and marks its numbers stale with the run's).

Usage: python scripts/fig4_example_voxel.py
"""

from __future__ import annotations

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTION_FUNCTIONS, CORRECTIONS
from mi_opacorr.outputs import write_csv

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "fig4_example_voxel"
UNIT_SAMPLE = 67.0
SAMPLES = (67.0, 69.2, 73.4, 78.6, 84.8)
#: The corrections the paper's figure compares (geometric is this project's).
MODES = tuple(m for m in CORRECTIONS if m != "geometric")

#: Degenerate voxels (8-bit values, N = 5 unless stated by the tuple's length).
DEGENERATE = {
    "zero unit sample, dense later": (0.0, 64.0, 128.0, 192.0, 255.0),
    "all zero": (0.0, 0.0, 0.0, 0.0, 0.0),
    "opaque unit sample": (255.0, 10.0, 10.0, 10.0, 10.0),
    "near-zero unit sample": (1.0, 64.0, 128.0, 192.0, 255.0),
    "all near one": (254.0, 254.5, 254.9, 254.99, 254.999),
    "homogeneous 128": (128.0,) * 5,
}


def voxel_rows(label: str, values) -> list[dict]:


    a = [float(v) / 255.0 for v in values]
    rows = [{"voxel": label, "mode": "unit", "p": "", "corrected": f"{a[0]:.6f}",
             "opacity": f"{a[0]:.6f}", "intensity": f"{a[0] * a[0]:.6f}"}]
    for mode in MODES:
        corrected = CORRECTION_FUNCTIONS[mode]([mi.Float([x, x]) for x in a])
        dr.eval(corrected)
        c = [float(np.asarray(x)[0]) for x in corrected]
        T, intensity = 1.0, 0.0
        for color, alpha in zip(a, c, strict=True):
            intensity += T * color * alpha
            T *= 1.0 - alpha
        p = c[0] / a[0] if mode in ("newman", "exact") and a[0] > 0 else (
            0.0 if mode in ("newman", "exact") else "")
        rows.append({"voxel": label, "mode": mode,
                     "p": f"{p:.6f}" if p != "" else "",
                     "corrected": " ".join(f"{x:.6f}" for x in c),
                     "opacity": f"{1.0 - T:.6f}", "intensity": f"{intensity:.6f}"})
    return rows


def plot(rows: list[dict], path) -> None:


    labels = [r["mode"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2), constrained_layout=True)
    for ax, key in zip(axes, ("opacity", "intensity"), strict=True):
        values = [float(r[key]) for r in rows]
        ax.bar(labels, values, color=["0.5", "C3", "C0", "C2", "C1"])
        ax.axhline(values[0], color="0.3", lw=0.8, ls="--")
        for i, v in enumerate(values):
            ax.text(i, v, f"{v:.4f}", ha="center", va="bottom", fontsize=7)
        ax.set_title(f"resultant {key}")
    fig.suptitle("Example voxel: unit 67.0; 5x 67.0, 69.2, 73.4, 78.6, 84.8")
    fig.savefig(path, dpi=120)


def main() -> None:
    run = harness.start(NAME, __doc__)
    rows = voxel_rows("example", SAMPLES)
    degenerate = [r for label, v in DEGENERATE.items() for r in voxel_rows(label, v)]
    write_csv(run.out / f"{NAME}_degenerate.csv", degenerate)
    run.finish(rows, plot=lambda path: plot(rows, path), samples=SAMPLES,
               unit_sample=UNIT_SAMPLE, degenerate=DEGENERATE)
    for r in rows + degenerate:
        print(r)


if __name__ == "__main__":
    main()
