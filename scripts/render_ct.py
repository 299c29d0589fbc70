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

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

TRANSFERS = ("gray", "shaded")
DATASETS = ("lobster", "engine", "foot")
MODES = ("none", "lacroute", "newman")
OVERSAMPLING = 5


def compute(names, resolution: int, variant: str, transfer: str):
    import mitsuba as mi

    import mi_opacorr
    from mi_opacorr.scenes import scene_path

    mi_opacorr.set_variant(variant)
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
        panels[name] = [images[k] for k in ("unit", *MODES)]
    return rows, panels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=list(DATASETS))
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--transfer", nargs="+", choices=TRANSFERS, default=list(TRANSFERS))
    parser.add_argument("--variant", default="llvm_ad_rgb")
    parser.add_argument("--data-dir", default=None, help="CT data folder for make_volumes")
    args = parser.parse_args()
    from mi_opacorr.experiment import FIGURES, panel, write_csv, write_png, write_sidecar

    make = [sys.executable, str(Path(__file__).with_name("make_volumes.py")), *args.names]
    if args.data_dir:
        make += ["--data-dir", args.data_dir]
    if subprocess.run(make, stdout=subprocess.DEVNULL).returncode:
        sys.exit(2)
    for transfer in args.transfer:
        start = time.perf_counter()
        rows, panels = compute(args.names, args.resolution, args.variant, transfer)
        for name, images in panels.items():
            write_png(FIGURES / f"ct_{name}_{transfer}.png", panel(images))
        write_csv(FIGURES / f"ct_{transfer}.csv", rows)
        write_sidecar(FIGURES / f"ct_{transfer}.json", time.perf_counter() - start,
                      resolution=args.resolution, oversampling=OVERSAMPLING, transfer=transfer,
                      panels="unit | none | lacroute | newman (5x)")
        for row in rows:
            print(row)


if __name__ == "__main__":
    main()
