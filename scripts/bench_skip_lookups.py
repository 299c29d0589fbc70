"""How the primal looks its empty-space skips up: the rows' bits, the cube once a cell, the
cube every step, against no skips.

Where empty-space skipping is on, each unit step asks whether it lies in empty macro cells
(:func:`mi_opacorr.march.skippable_steps`). Rays running exactly along a grid axis read the
bits of their row of cells (``rows``: one word gathered in 32 cells, the run of empty cells
ahead counted in it; the render plan's choice); rays near an axis look the cube of empty
cells around the step up once a cell, inside a branch (``gated``: ``_row_skips`` off);
``every_step``: the cube looked up every unit step (``_gated_skips`` off too, what oblique
rays do); ``no_skips``: the ray clip alone (skipping off, the visible box kept). Skipping is
forced on for the first three (whatever the planner would choose), so that the columns time
the lookups themselves. On the user's path (``load_volume``, the packed grid, the planner's
read strategy), lacroute, the thin ramp of bench_user_path (termination off), 512^2, warm
medians of ``--repeats`` interleaved renders (the first render, its JIT compile, apart): the
CTs of ``../shared/data`` with empty space (foot, engine, lobster), gray and shaded,
N = 1, 2, 5, views -z, +x and 30,20 (oblique: rows and gated fall back to the cube every
step, so those columns time the same march: the run's noise). ``identical``: every
column's image equals ``no_skips``' bit for bit.

Outputs: figures/bench_skip_lookups{suffix}.{csv,json}.

Usage: python scripts/bench_skip_lookups.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import mitsuba as mi
import numpy as np
from bench_skip_branch import OVERSAMPLINGS, RESOLUTION, TRANSFERS, VIEWS, configure
from bench_skipping import force_skips, forced_skipping
from bench_user_path import opacity_scale, user_volume

from mi_opacorr import cpu, harness, plans
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_skip_lookups"
KINDS = ("foot", "engine", "lobster")
#: column -> (rows' bits, cube once a cell, skips on)
LOOKUPS = {"rows": (True, True, True), "gated": (False, True, True),
           "every_step": (False, False, True), "no_skips": (False, False, False)}


def measure(kind: str, volume, transfer: str, n: int, view: str, repeats: int) -> dict:
    scale = opacity_scale(max(volume.dims))

    def load(rows: bool, gated: bool, skips: bool) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          termination_threshold=1.0, max_value=255 / scale))
        integrator = scene.integrator()
        integrator._row_skips, integrator._gated_skips = rows, gated
        return force_skips(scene, skips)

    scenes = {name: load(*setting) for name, setting in LOOKUPS.items()}
    t = time_interleaved(scenes, repeats)
    ms = {name: 1e3 * t[name]["median"] for name in scenes}
    plain = t["no_skips"]["image"]
    integrator = scenes["rows"].integrator()
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": "thin ramp",
            "transfer": transfer, "oversampling": n, "view": view,
            "empty_cells": f"{100 * integrator._plan.skip.fraction:.0f}",
            **{f"{name}_ms": f"{ms[name]:.1f}" for name in scenes},
            **{f"no_skips_over_{name}": f"{ms['no_skips'] / ms[name]:.3f}"
               for name in ("rows", "gated", "every_step")},
            **{f"{name}_first_ms": f"{1e3 * t[name]['first']:.0f}" for name in scenes},
            "identical": all(np.array_equal(t[name]["image"], plain) for name in scenes),
            "read_strategy": integrator.read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    plans.skipping_pays = forced_skipping
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for kind in KINDS:
            _, volume = user_volume(Path(folder), kind, 256)
            for transfer, n, view in itertools.product(TRANSFERS, OVERSAMPLINGS, VIEWS):
                rows.append(measure(kind, volume, transfer, n, view, run.args.repeats))
                print(rows[-1], flush=True)
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               timing="mi_opacorr.timing, warm, the four columns round-robin")


if __name__ == "__main__":
    main()
