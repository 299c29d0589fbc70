"""Lee & Newman, Figs. 1, 2 and 5: CT datasets, gray (top row) and shaded (bottom row).

For lobster, engine and foot (scenes/<name>.xml, volumes from scripts/make_volumes.py): the
unit-sampled render (N = 1) and 5x oversampled renders with none / lacroute / newman, side by
side in figures/ct_<name>_<transfer>.png, for the gray transfer function and the shaded one
(Blinn–Phong, the scene's directional key light, gradient scheme 1). The CSV lists per render
the mean intensity and the mean and max absolute difference from the unit render (the
paper's visual argument: correction keeps the oversampled image close to the unit one, no
correction darkens/saturates it), and the render time.

Outputs: figures/ct_<transfer>.{csv,json}, figures/ct_<name>_<transfer>.png.

Usage: python scripts/render_ct.py [--resolution 512] [--transfer gray shaded] [--data-dir DIR]
       [NAME ...]
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.plots import Panel, image_rows
from mi_opacorr.scenes import scene_path

TRANSFERS = ("gray", "shaded")
DATASETS = ("lobster", "engine", "foot")
#: The corrections shown beside the unit render (the paper's Figs. 1, 2, 5).
MODES = ("none", "lacroute", "newman")
OVERSAMPLING = 5


def compute(names, resolution: int, transfer: str):
    rows, panels = [], {}
    for name in names:
        configs = [("unit", 1)] + [(mode, OVERSAMPLING) for mode in MODES]
        images = {}
        for label, n in configs:
            scene = mi.load_file(str(scene_path(name)), resolution=resolution, oversampling=n,
                                 correction="none" if label == "unit" else label,
                                 transfer=transfer)
            mi.render(scene)  # compile (or load the cached kernel) before timing
            start = time.perf_counter()
            image = np.array(mi.render(scene))
            elapsed = time.perf_counter() - start
            images[label] = image[..., :3]
            diff = np.abs(image[..., :3] - images["unit"]).mean(axis=-1)  # mean over R, G, B
            rows.append({"dataset": name, "transfer": transfer, "mode": label,
                         "oversampling": n, "mean_intensity": f"{image[..., :3].mean():.6f}",
                         "mean_abs_diff_to_unit": f"{diff.mean():.6f}",
                         "max_abs_diff_to_unit": f"{diff.max():.6f}",
                         "render_time_s": f"{elapsed:.4f}"})
        diffs = {r["mode"]: float(r["mean_abs_diff_to_unit"]) for r in rows
                 if r["dataset"] == name}
        panels[name] = [Panel(images["unit"], f"{name} {transfer}: unit (N = 1)")] + [
            Panel(images[m], f"{m}, N = {OVERSAMPLING}\nmean |diff to unit| {diffs[m]:.4f}")
            for m in MODES]
    return rows, panels


def configure(parser) -> None:
    parser.add_argument("names", nargs="*", default=list(DATASETS))
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--transfer", nargs="+", choices=TRANSFERS, default=list(TRANSFERS))
    parser.add_argument("--data-dir", default=None, help="CT data folder for make_volumes")


def main() -> None:
    args = harness.start("ct", __doc__, configure).args
    make = [sys.executable, str(Path(__file__).with_name("make_volumes.py")), *args.names]
    if args.data_dir:
        make += ["--data-dir", args.data_dir]
    if subprocess.run(make, stdout=subprocess.DEVNULL).returncode:
        sys.exit(2)
    for transfer in args.transfer:
        run = harness.Run(f"ct_{transfer}", args)  # one table per transfer function
        rows, panels = compute(args.names, args.resolution, transfer)
        for name, images in panels.items():
            image_rows(run.out / f"ct_{name}_{transfer}.png", [images], panel_inches=3.2)
        run.finish(rows, resolution=args.resolution, oversampling=OVERSAMPLING,
                   transfer=transfer, panels="unit | none | lacroute | newman (5x)")
        for row in rows:
            print(row)


if __name__ == "__main__":
    main()
