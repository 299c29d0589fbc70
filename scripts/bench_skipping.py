"""Empty-space skipping: speed-up and image difference on CT data, on and off side by side.

The engine, the foot and the full lobster (their generated float32 volumes, placed with the
datasets' spacings), viewed along -z at 512^2, with Eq 7 (``M`` = the data maximum) and with
the ``window`` preset (air transparent below Otsu's threshold), lacroute at N = 1, 2 and 5 and
newman at N = 5: warm renders with ``empty_space_skipping`` false and true timed round-robin
(``--repeats``), the fraction of empty macro cells, the speed-up (median plain / median
skipping) and the largest pixel difference (0 means bit for bit). Skipping is forced on
wherever a cell is empty, so that every fraction is measured; ``auto`` says what the
integrator takes by itself after its first render on this machine
(:func:`mi_opacorr.plans.skipping_pays`: off below 5 % empty cells, on from 50 %, measured
by the planner between, with a plan cache of the run's own), and ``auto_over_best`` the
median time of that choice over the faster of the two; ``rule`` and ``rule_over_best`` the
same for the built-in rule alone (:func:`mi_opacorr.plans.min_empty_fraction`).

Outputs: figures/bench_skipping.{csv,json}.

Usage: python scripts/bench_skipping.py [--repeats 5] [--resolution 512]
"""

from __future__ import annotations

import contextlib
import os
import tempfile

import mitsuba as mi
import numpy as np

from mi_opacorr import datasets, harness, plans
from mi_opacorr.scenes import ensure_generated
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_skipping"
DATASETS = ("engine", "foot", "lobster")
TRANSFER_FUNCTIONS = {"eq7": {}, "window": {"transfer_function": "window"}}
CONFIGS = (("lacroute", 1), ("lacroute", 2), ("lacroute", 5), ("newman", 5))


def load(volume, resolution: int, mode: str, n: int, tf: dict, **extra) -> mi.Scene:
    return mi.load_dict(volume_scene(volume, "-z", (resolution, resolution), correction=mode,
                                     oversampling=n, **tf, **extra))


def automatic_choice(*config) -> bool:
    """Whether the integrator skips by itself once its first render settled the choice."""
    scene = load(*config)
    mi.render(scene)
    return scene.integrator()._plan.skip is not None


@contextlib.contextmanager
def skipping_forced():
    """Within: skipping on wherever a cell is empty (every fraction measured), for the
    scenes loaded and for the axis-view twins their renders make."""
    rule = plans.skipping_pays
    plans.skipping_pays = lambda integrator, macro: plans.every_view(macro.fraction > 0.0)
    try:
        yield
    finally:
        plans.skipping_pays = rule


def rows_for(name: str, resolution: int, repeats: int) -> list[dict]:
    """One dataset's rows."""
    volume = load_volume(ensure_generated(name), spacing=datasets.DATASETS[name].spacing)
    rows = []
    for tf_name, tf in TRANSFER_FUNCTIONS.items():
        for mode, n in CONFIGS:
            config = (volume, resolution, mode, n, tf)
            auto = automatic_choice(*config)
            with skipping_forced():
                scenes = {skip: load(*config, empty_space_skipping=skip)
                          for skip in (False, True)}
                t = time_interleaved(scenes, repeats)
            macro = scenes[True].integrator()._plan.skip
            best = min(t[False]["median"], t[True]["median"])
            rule = macro is not None and macro.fraction >= plans.min_empty_fraction(n)
            rows.append({
                "dataset": name, "transfer": tf_name, "mode": mode, "oversampling": n,
                "empty_cells": f"{macro.fraction:.3f}" if macro else "0",
                "auto": "on" if auto else "off",
                "auto_over_best": f"{t[auto]['median'] / best:.2f}",
                "rule": "on" if rule else "off",
                "rule_over_best": f"{t[rule]['median'] / best:.2f}",
                "plain_ms": f"{1e3 * t[False]['median']:.2f}",
                "skipping_ms": f"{1e3 * t[True]['median']:.2f}",
                "speedup": f"{t[False]['median'] / t[True]['median']:.2f}",
                "max_abs_difference": f"{np.abs(t[False]['image'] - t[True]['image']).max():.3g}",
                "repeats": repeats})
            print(rows[-1], flush=True)
    return rows


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--resolution", type=int, default=512)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    with tempfile.TemporaryDirectory(prefix="plans-") as cache:  # this run's own plans
        os.environ["MI_OPACORR_CACHE_DIR"] = cache
        rows = [r for name in DATASETS
                for r in rows_for(name, run.args.resolution, run.args.repeats)]
    run.finish(rows, resolution=run.args.resolution, repeats=run.args.repeats,
               timing="mi_opacorr.timing, warm, skipping on/off round-robin")


if __name__ == "__main__":
    main()
