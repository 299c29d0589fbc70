"""Error against run time through a transfer function with a sharp feature: the experiment the
paper did not run.

A narrow opacity peak (opacity 0 -> 0.8 -> 0 over +-5.5 data values around 127.5 of 0..255,
gray colour from Eq 7) on Marschner–Lobb (256^2, along -z, termination off) against the
gold standard integrated through the same TF (mi_opacorr.gold with ``classify``), and a
narrow peak on the engine (around 160) against lacroute N = 64 through it (convergence to the
high-N limit of the same reconstruction). Every correction mode x N, the unit render,
pre-integration through the TF (its table) at N = 1, 2, and jittered starts; each panel one
interleaved sweep (as scripts/error_vs_time.py, whose panels use Eq 7).

Outputs: figures/error_vs_time_tf.{png,csv,json} (Pareto front marked).

Usage: python scripts/error_vs_time_tf.py [--repeats 5] [--resolution 256]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import mitsuba as mi
import numpy as np
from error_vs_time import REFERENCE_N, panel_rows, panel_spec, plot

from mi_opacorr import harness
from mi_opacorr.gold import gold_intensity
from mi_opacorr.scenefiles import load_scene
from mi_opacorr.scenes import camera_rays, ensure_generated, ensure_marschner_lobb, scene_path
from mi_opacorr.volumes import EIGHT_BIT_MAX

NAME = "error_vs_time_tf"
#: The sharp features: (data value, opacity) control points of each dataset's TF.
PEAKS = {
    "marschner_lobb": ((0.0, 0.0), (122.0, 0.0), (127.5, 0.8), (133.0, 0.0), (255.0, 0.0)),
    "engine": ((0.0, 0.0), (154.0, 0.0), (160.0, 0.8), (166.0, 0.0), (255.0, 0.0)),
}


def points(peak) -> str:
    return " ".join(f"{x:g} {a:g}" for x, a in peak)


def ml_gold(resolution: int) -> np.ndarray:
    """The gold standard through the peak on the scene's own camera rays."""
    xs, ys = np.array(PEAKS["marschner_lobb"]).T
    scene = load_scene(scene_path("marschner_lobb"), {"resolution": resolution})
    origins, directions, shape = camera_rays(scene)

    def classify(rho):  # data value D = 255 rho (the 8-bit scale of the grid)
        return np.interp(EIGHT_BIT_MAX * rho, xs, ys), rho

    gold, _ = gold_intensity(origins, directions, unit_step=scene.integrator().unit_step,
                             classify=classify)
    return gold.reshape(shape)


def compute(resolution: int, repeats: int, out) -> list[dict]:
    ensure_marschner_lobb()
    ensure_generated("engine")
    rows = []
    for name, reference, offset in (("marschner_lobb", ml_gold(resolution), 0.0),
                                    ("engine", {"correction": "lacroute",
                                                "oversampling": REFERENCE_N,
                                                "sample_offset": 0.0, "jitter": False,
                                                "spp": 1}, 0.0)):
        spec = panel_spec(f"tf_{name}", name, resolution, offset, repeats, reference)
        spec["fixed"]["opacity_points"] = points(PEAKS[name])
        label = "ML vs TF gold" if name == "marschner_lobb" else \
            f"engine vs lacroute N={REFERENCE_N}"
        rows += panel_rows(f"{label}, narrow opacity peak", spec, out)
    return rows


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    with tempfile.TemporaryDirectory() as scratch:
        rows = compute(run.args.resolution, run.args.repeats, Path(scratch))
    table = [{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}
             for r in rows]
    run.finish(table, plot=lambda path: plot(table, path), resolution=run.args.resolution,
               repeats=run.args.repeats, peaks=PEAKS, variant=mi.variant())
    for r in table:
        if r["pareto"]:
            print(r)


if __name__ == "__main__":
    main()
