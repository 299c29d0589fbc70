"""Lee & Newman, Fig. 7: Marschner–Lobb 64^3 renders against the analytic gold standard.

Renders ``scenes/marschner_lobb.xml`` unit-sampled (N = 1) and oversampled with none /
lacroute / newman at N in {2, 3, 5, 10}, and the continuous emission–absorption gold standard
(``mi_opacorr.gold``) along the same rays; reports the mean absolute pixel difference of the
intensity (on [0, 1]) against gold. Early ray termination is off here (threshold 1), so the
errors measure sampling and correction only. Rows are given for the 8-bit quantized grid (the
paper's setup), for the unquantized float grid, and for the sampling scheme applied to the
analytic density itself (volume "analytic": no grid, no reconstruction), for unit samples at
voxel centres (sample_offset 0.5, default) and at the start of each unit step (0); each for
two views:
along -z (the scene's default, rings facing the camera; the figure) and the side view (+y).

Outputs: figures/fig7_marschner_lobb.{png,csv,json,exr}
(png: per view, gold | unit | every correction at 5x with its mean error, and the |error| maps
below them on one colour scale; the EXR holds every image shown).

Usage: python scripts/fig7_marschner_lobb.py [--variant llvm_ad_rgb] [--resolution 256]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.gold import GOLD_SUBSTEPS, gold_intensity, point_sampled
from mi_opacorr.outputs import read_exr_channel, write_exr
from mi_opacorr.plots import Panel, image_rows
from mi_opacorr.scenes import camera_rays, ensure_marschner_lobb, scene_path
from mi_opacorr.sweep import read_metrics, run
from mi_opacorr.volumes import marschner_lobb

NAME = "fig7_marschner_lobb"
MODES = CORRECTIONS
OVERSAMPLINGS = (2, 3, 5, 10)
FIGURE_N = 5

#: N of the "analytic" rows: the integrator's sampling scheme on the exact density (no
#: reconstruction error): lacroute at both offsets, the other corrections at the default.
SCHEME_OVERSAMPLINGS = (1, 2, 5, 10, 32)
SCHEME_MODES = ("none", "newman", "exact", "geometric")


def scheme_configs() -> list[tuple[float, str, int]]:
    """(sample_offset, mode, N) of the analytic rows."""
    out = [(offset, "lacroute", n) for offset in SAMPLE_OFFSETS for n in SCHEME_OVERSAMPLINGS]
    return out + [(SAMPLE_OFFSETS[0], mode, n) for mode in SCHEME_MODES
                  for n in SCHEME_OVERSAMPLINGS if n > 1]

#: Unit-sample positions compared: voxel centres (the default) and the step's start.
SAMPLE_OFFSETS = (0.5, 0.0)

#: Camera views (origin, up) of scenes/marschner_lobb.xml; the figure shows the first.
VIEWS = {"z": ("0, 0, 3", "0, 1, 0"), "side": ("0, -3, 0", "0, 0, 1")}
PAPER = {"none": 0.1200, "lacroute": 0.0895, "newman": 0.0894}  # mean error at 5x (Fig. 7)



def compute(resolution: int, out: Path) -> tuple[list[dict], dict[str, np.ndarray], dict]:
    volumes = {"u8": ensure_marschner_lobb(quantize=True),
               "f32": ensure_marschner_lobb(quantize=False)}
    volume_names = {str(path): name for name, path in volumes.items()}

    def load(view: str, volume: str, correction: str, n: int, offset: float = 0.5):
        origin, up = VIEWS[view]
        return mi.load_file(str(scene_path("marschner_lobb")), resolution=resolution,
                            correction=correction, oversampling=n, termination_threshold=1,
                            volume=str(volumes[volume]), origin=origin, up=up,
                            sample_offset=offset)

    def row(view, volume, mode, n, offset, intensity, gold):
        err = np.abs(intensity - gold)
        return {"view": view, "volume": volume, "sample_offset": offset, "mode": mode,
                "oversampling": n, "mean_abs_error": f"{err.mean():.6f}",
                "max_abs_error": f"{err.max():.6f}", "rmse": f"{np.sqrt((err ** 2).mean()):.6f}",
                "mean_intensity": f"{intensity.mean():.6f}",
                "gold_mean_intensity": f"{gold.mean():.6f}"}

    rows, images, info = [], {}, {"gold_substeps": GOLD_SUBSTEPS, "resolution": resolution,
                                  "termination_threshold": 1.0, "paper_mean_error_5x": PAPER}
    configs = [("unit", 1)] + [(m, n) for n in OVERSAMPLINGS for m in MODES]
    for view in VIEWS:
        reference_scene = load(view, "u8", "none", 1)
        origins, directions, shape = camera_rays(reference_scene)
        start = time.perf_counter()
        gold, gold_err = gold_intensity(origins, directions, substeps=GOLD_SUBSTEPS,
                                        unit_step=reference_scene.integrator().unit_step)
        gold = gold.reshape(shape)
        info[f"gold_{view}_error_estimate_max"] = float(gold_err.max())
        info[f"gold_{view}_time_s"] = time.perf_counter() - start
        images[f"{view}_gold"] = gold
        # The sampling scheme alone (analytic density, no grid): its error against gold;
        # every correction at the default offset, lacroute at both.
        for offset, mode, n in scheme_configs():
            scheme = point_sampled(marschner_lobb, origins, directions, oversampling=n,
                                   correction=mode, sample_offset=offset,
                                   unit_step=reference_scene.integrator().unit_step)
            rows.append(row(view, "analytic", "unit" if n == 1 else mode, n, offset,
                            scheme.reshape(shape), gold))
        # The grid renders: one sweep (mi_opacorr.sweep) per view against its gold.
        origin, up = VIEWS[view]
        spec = {"sweep": {"name": f"fig7_{view}", "scenes": [str(scene_path("marschner_lobb"))],
                          "reference": gold},
                "fixed": {"resolution": resolution, "termination_threshold": 1,
                          "origin": origin, "up": up},
                "cells": [{"volume": str(volumes[volume]), "sample_offset": offset,
                           "correction": "none" if mode == "unit" else mode,
                           "oversampling": n}
                          for volume, offset in [("u8", 0.5), ("f32", 0.5), ("u8", 0.0)]
                          for mode, n in configs]}
        folder = run(spec, out=out, log=lambda _: None)
        for r in read_metrics(folder):
            volume, offset, n = volume_names[r["volume"]], float(r["sample_offset"]), int(
                r["oversampling"])
            mode = "unit" if (r["correction"], n) == ("none", 1) else r["correction"]
            intensity = read_exr_channel(folder / f"{r['cell']}.exr", "R")
            rows.append(row(view, volume, mode, n, offset, intensity, gold))
            if (volume, offset) == ("u8", 0.5) and (mode == "unit" or n == FIGURE_N):
                images[f"{view}_{mode}"] = intensity
    return rows, images, info


def plot(images: dict[str, np.ndarray], rows: list[dict], path) -> None:
    """Per view: gold | unit | none | lacroute | newman | exact | geometric at 5x, each
    labelled with its mean error, and below them the |error| maps on one colour scale."""
    order = ["unit", *MODES]
    errors = {(r["view"], r["mode"]): float(r["mean_abs_error"]) for r in rows
              if (r["volume"], r["sample_offset"]) == ("u8", 0.5)
              and r["oversampling"] in (1, FIGURE_N)}
    figure_rows = []
    for view, name in (("z", "view along -z"), ("side", "side view (+y)")):
        renders = [Panel(images[f"{view}_gold"], f"gold ({name})")]
        maps = [Panel(None)]  # no error map under the gold standard itself
        for mode in order:
            n = 1 if mode == "unit" else FIGURE_N
            label = f"{mode}, N = {n}\nmean |err| {errors[(view, mode)]:.5f}"
            renders.append(Panel(images[f"{view}_{mode}"], label))
            maps.append(Panel(np.abs(images[f"{view}_{mode}"] - images[f"{view}_gold"]),
                              f"|{mode} - gold|", error=True))
        figure_rows += [renders, maps]
    image_rows(path, figure_rows, "Marschner-Lobb 64^3 (8-bit), 256^2, termination off, "
               "sample offset 0.5", error_label="|intensity - gold|")


def main() -> None:
    run_ = harness.start(NAME, __doc__, lambda p: p.add_argument("--resolution", type=int,
                                                                 default=256))
    with tempfile.TemporaryDirectory() as scratch:
        rows, images, info = compute(run_.args.resolution, Path(scratch))
    run_.out.mkdir(parents=True, exist_ok=True)
    write_exr(run_.path(ext="exr"), images)
    run_.finish(rows, plot=lambda path: plot(images, rows, path), **info)
    for row in rows:
        if (row["volume"], row["sample_offset"]) == ("u8", 0.5) and row["oversampling"] in (
                1, FIGURE_N):
            paper = PAPER.get(row["mode"], "")
            print(f"{row['view']:>4} {row['mode']:>9} N={row['oversampling']:<2} mean |err| "
                  f"{row['mean_abs_error']}  (paper: {paper})")


if __name__ == "__main__":
    main()
