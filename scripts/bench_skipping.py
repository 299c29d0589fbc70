"""Empty-space skipping: speed-up and image difference on CT data, on and off side by side.

The engine, the foot and the full lobster (their generated float32 volumes, placed with the
datasets' spacings), viewed along -z at 512^2, with Eq 7 (``M`` = the data maximum) and with
the ``window`` preset (air transparent below Otsu's threshold), lacroute at N = 1, 2 and 5 and
newman at N = 5: warm renders with ``empty_space_skipping`` false and true timed round-robin
(``--repeats``), the fraction of empty macro cells, the speed-up (median plain / median
skipping) and the largest pixel difference (0 means bit for bit). Skipping is forced on
wherever a cell is empty, so that every fraction is measured; ``auto`` says whether the
integrator takes it by itself (:func:`mi_opacorr.plans.min_empty_fraction`).

Outputs: figures/bench_skipping.{csv,json}.

Usage: python scripts/bench_skipping.py [--repeats 5] [--resolution 512]
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from mi_opacorr import datasets, harness
from mi_opacorr.scenes import ensure_generated
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_skipping"
DATASETS = ("engine", "foot", "lobster")
TRANSFER_FUNCTIONS = {"eq7": {}, "window": {"transfer_function": "window"}}
CONFIGS = (("lacroute", 1), ("lacroute", 2), ("lacroute", 5), ("newman", 5))


def rows_for(name: str, resolution: int, repeats: int, rule) -> list[dict]:
    """One dataset's rows; ``rule(N)``: the share of empty cells the integrator skips from."""
    volume = load_volume(ensure_generated(name), spacing=datasets.DATASETS[name].spacing)
    rows = []
    for tf_name, tf in TRANSFER_FUNCTIONS.items():
        for mode, n in CONFIGS:
            scenes = {skip: mi.load_dict(volume_scene(
                volume, "-z", (resolution, resolution), correction=mode, oversampling=n,
                empty_space_skipping=skip, **tf)) for skip in (False, True)}
            macro = scenes[True].integrator()._plan.skip
            auto = macro is not None and macro.fraction >= rule(n)
            t = time_interleaved(scenes, repeats)
            rows.append({
                "dataset": name, "transfer": tf_name, "mode": mode, "oversampling": n,
                "empty_cells": f"{macro.fraction:.3f}" if macro else "0",
                "auto": "on" if auto else "off",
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
    # measure every fraction: the integrator's own rule, kept for the `auto` column, is
    # replaced by "any empty cell" while the scenes load
    from mi_opacorr import plans  # needs the variant harness.start set

    rule = plans.min_empty_fraction
    plans.min_empty_fraction = lambda oversampling: 1e-9
    rows = [r for name in DATASETS
            for r in rows_for(name, run.args.resolution, run.args.repeats, rule)]
    run.finish(rows, resolution=run.args.resolution, repeats=run.args.repeats,
               timing="mi_opacorr.timing, warm, skipping on/off round-robin")


if __name__ == "__main__":
    main()
