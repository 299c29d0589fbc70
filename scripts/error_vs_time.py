"""Error against run time: which correction and N buy the most accuracy per second.

Marschner–Lobb (scenes/marschner_lobb.xml, 256^2, view along -z, termination off): mean
absolute pixel error against the analytic gold standard (mi_opacorr.gold) versus the median
warm render time, for every correction mode and N (plus the field's baselines:
pre-integration at N = 1, 2 and jittered ray starts at several samples per pixel), with the
unit samples on voxel centres
(sample_offset 0.5, the default) and at the start of each unit step (0). Engine
(scenes/engine.xml, 256^2): the same against a lacroute N = 64 render (there is no analytic
gold for CT data, so this measures convergence to the high-N limit of the same
reconstruction, not accuracy). Each panel is one sweep (mi_opacorr.sweep, interleaved
timing: all configurations rendered round-robin, compile excluded and reported apart).

Outputs: figures/error_vs_time.{png,csv,json}; the Pareto front (no other point is both
faster and more accurate) is marked in the CSV and the plot.

Usage: python scripts/error_vs_time.py [--repeats 5] [--resolution 256]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import matplotlib

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.plots import log_axis
from mi_opacorr.scenes import ensure_marschner_lobb, scene_path
from mi_opacorr.sweep import read_metrics, run

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "error_vs_time"
MODES = CORRECTIONS
OVERSAMPLINGS = (1, 2, 3, 5, 8, 10, 16)

#: The field's baselines: pre-integration at N = 1, 2 and jittered ray starts
#: (lacroute, several samples per pixel averaging the ray offsets), as (mode, N, spp, jitter).
BASELINES = [("preintegrated", 1, 1, False), ("preintegrated", 2, 1, False),
             ("lacroute", 1, 4, True), ("lacroute", 1, 16, True), ("lacroute", 2, 4, True),
             ("preintegrated", 1, 16, True)]
REFERENCE_N = 64
def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """True where no other point has both smaller time and smaller error."""
    return [not any((t2 <= t and e2 < e) or (t2 < t and e2 <= e) for t2, e2 in points)
            for t, e in points]


def panel_spec(name: str, scene_name: str, resolution: int, offset: float, repeats: int,
               reference) -> dict:
    """One panel as a sweep (mi_opacorr.sweep): every mode x N, the unit render and the
    baselines, timed interleaved."""

    return {
        "sweep": {"name": name, "scenes": [str(scene_path(scene_name))],
                  "reference": reference, "timing": "interleaved", "repeats": repeats},
        "fixed": {"resolution": resolution, "termination_threshold": 1,
                  "sample_offset": offset, "jitter": False, "spp": 1},
        "parameters": {"correction": list(MODES), "oversampling": list(OVERSAMPLINGS[1:])},
        "cells": [{"correction": "none", "oversampling": 1}] + [
            {"correction": m, "oversampling": n, "spp": spp, "jitter": jitter}
            for m, n, spp, jitter in BASELINES],
    }


def panel_rows(panel: str, spec: dict, out) -> list[dict]:

    rows = []
    for r in read_metrics(run(spec, out=out, log=print)):
        jitter = r["jitter"] == "True"
        n = int(r["oversampling"])
        mode = "unit" if (r["correction"], n, jitter) == ("none", 1, False) else r["correction"]
        rows.append({"panel": panel, "mode": f"{mode}+jitter" if jitter else mode,
                     "oversampling": n, "spp": int(r["spp"]),
                     "sample_offset": "jittered" if jitter else float(r["sample_offset"]),
                     "mean_abs_error": float(r["mean_abs_error"]),
                     "median_s": float(r["time_s"]), "min_s": float(r["time_min_s"]),
                     "max_s": float(r["time_max_s"]), "compile_s": float(r["compile_s"])})
    for row, front in zip(rows, pareto([(r["median_s"], r["mean_abs_error"]) for r in rows]),
                          strict=True):
        row["pareto"] = front
    return rows


def compute(resolution: int, repeats: int, out) -> list[dict]:

    ensure_marschner_lobb()
    engine_reference = {"correction": "lacroute", "oversampling": REFERENCE_N,
                        "sample_offset": 0.0, "jitter": False, "spp": 1}
    rows = []
    for offset in (0.5, 0.0):
        rows += panel_rows(f"ML vs gold, offset {offset}", panel_spec(
            f"ml_offset_{offset}", "marschner_lobb", resolution, offset, repeats, "gold"), out)
    rows += panel_rows(f"engine vs lacroute N={REFERENCE_N}", panel_spec(
        "engine", "engine", resolution, 0.0, repeats, engine_reference), out)
    return rows


def plot(rows: list[dict], path) -> None:


    panels = list(dict.fromkeys(r["panel"] for r in rows))
    markers = {"unit": "k*", "none": "C3o", "lacroute": "C0s", "newman": "C2^",
               "exact": "C1v", "geometric": "C4D", "preintegrated": "C5P",
               "lacroute+jitter": "C6X", "preintegrated+jitter": "C7p"}
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4),
                             constrained_layout=True)
    for ax, panel in zip(axes, panels, strict=True):
        sub = [r for r in rows if r["panel"] == panel]
        for mode, marker in markers.items():
            pts = [r for r in sub if r["mode"] == mode]
            ax.loglog([1e3 * float(r["median_s"]) for r in pts],
                      [float(r["mean_abs_error"]) for r in pts], marker, ms=5, label=mode,
                      alpha=0.85)
            for r in pts:  # only the front's points are labelled (the rest overlap)
                if r["pareto"] not in (True, "True"):
                    continue
                spp = int(r["spp"])
                ax.annotate(f"{r['oversampling']}" + (f"x{spp}spp" if spp > 1 else ""),
                            (1e3 * float(r["median_s"]),
                                                     float(r["mean_abs_error"])),
                            fontsize=6, xytext=(2, 2), textcoords="offset points")
        front = sorted((r for r in sub if r["pareto"] in (True, "True")),
                       key=lambda r: float(r["median_s"]))
        ax.loglog([1e3 * float(r["median_s"]) for r in front],
                  [float(r["mean_abs_error"]) for r in front], "k--", lw=0.8,
                  label="Pareto front")
        ax.set_title(panel, fontsize=9)
        log_axis(ax, "x")
        log_axis(ax, "y")
        ax.set_xlabel("median render time [ms]")
        ax.set_ylabel("mean |error|")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--keep", metavar="DIR", default=None,
                        help="keep the sweeps' images and metrics in DIR (a rerun resumes "
                             "there); default: a temporary folder, every cell rendered anew")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    with tempfile.TemporaryDirectory() as scratch:
        rows = compute(args.resolution, args.repeats, Path(args.keep or scratch))
    table = [{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}
             for r in rows]
    run.finish(table, plot=lambda path: plot(table, path), resolution=args.resolution,
               repeats=args.repeats, engine_reference=f"lacroute N={REFERENCE_N}, sample_offset 0")
    for r in table:
        if r["pareto"]:
            print(r)


if __name__ == "__main__":
    main()
