"""The branched unit step against the unrolled one where the primal skips empty space, and
the skips over 4^3 macro cells against 8^3.

Where empty-space skipping is on, the unrolled unit step (:func:`mi_opacorr.march.voxel_step`)
reads and classifies its N samples in every lane and then drops them in the lanes that skip;
the branched step (:func:`mi_opacorr.march.branched_voxel_step`) decides the skips first and
reads the samples inside a symbolic ``if``, which a packet whose lanes all skip jumps over.
This script times the two side by side (``branched``: the render plan's own choice, taken
near a grid axis; ``unrolled``: ``_branch_skips`` off) on the user's path (``load_volume``,
the packed grid, the planner's read strategy), lacroute, 512^2, warm medians of
``--repeats`` interleaved renders (the first render, its JIT compile, apart): the CTs of
``../shared/data`` under their ``window`` preset (early termination at 0.99), gray and
shaded, N = 1, 2, 5, views -z, +x and 30,20 (oblique: the plan keeps the unrolled step, so
both columns time the same march there, a measure of the run's noise). ``branched`` says
whether the plan took the branch; ``identical``: the two images equal bit for bit.
``cells4`` and ``cells8``: the render's own march over the macro cells it builds (4^3
voxels, :data:`mi_opacorr.storage.MACRO_CELL`) and over 8^3 cells (their ranges by
:func:`mi_opacorr.storage.macro_ranges`, the same 1-voxel apron), both on the grid as stored
(``axis_twins`` off: a twin builds its cells itself); ``cells_identical``: their images.

Outputs: figures/bench_skip_branch{suffix}.{csv,json}.

Usage: python scripts/bench_skip_branch.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import itertools
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path

import mitsuba as mi
import numpy as np
from bench_sample_loop import camera_rays
from bench_user_path import user_volume

from mi_opacorr import cpu, harness, plans, storage
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_skip_branch"
RESOLUTION = (512, 512)
VIEWS = ("-z", "+x", "30,20")
KINDS = ("foot", "engine", "lobster", "tooth")
TRANSFERS = ("gray", "shaded")
OVERSAMPLINGS = (1, 2, 5)


#: The macro cells compared with the render's own (voxels per axis).
WIDE_CELL = 8


def measure(kind: str, volume, transfer: str, n: int, view: str, repeats: int) -> dict:
    def load(branch: bool = True, twins: bool = True, cell: int | None = None) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          transfer_function="window"))
        integrator = scene.integrator()
        integrator._branch_skips = branch
        integrator._axis_twins = twins
        if cell is not None:
            ranges = storage.macro_ranges(np.asarray(volume.data), cell, storage.MACRO_APRON)
            plans.install_empty_space(integrator, ranges, cell)
        return scene

    scenes = {"branched": load(), "unrolled": load(branch=False),
              "cells4": load(twins=False), "cells8": load(twins=False, cell=WIDE_CELL)}
    t = time_interleaved(scenes, repeats)  # its first renders settle the planner's choices
    integrator = scenes["branched"].integrator()
    with integrator._axis_views.along(integrator, camera_rays(scenes["branched"])):
        plan = plans.render_plan(integrator, camera_rays(scenes["branched"]))
    ms = {name: 1e3 * t[name]["median"] for name in scenes}
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": "window",
            "transfer": transfer, "oversampling": n, "view": view,
            "skipping": integrator._plan.skip is not None,
            "branched": plan.branch_skips, "sample_loop": plan.sample_loop,
            **{f"{name}_ms": f"{ms[name]:.1f}" for name in scenes},
            "unrolled_over_branched": f"{ms['unrolled'] / ms['branched']:.3f}",
            **{f"{name}_first_ms": f"{1e3 * t[name]['first']:.0f}" for name in scenes},
            "identical": bool(np.array_equal(t["branched"]["image"], t["unrolled"]["image"])),
            "cells8_over_cells4": f"{ms['cells8'] / ms['cells4']:.3f}",
            "cells_identical": bool(np.array_equal(t["cells4"]["image"], t["cells8"]["image"])),
            "empty_cells4": f"{100 * scenes['cells4'].integrator()._plan.skip.fraction:.0f}",
            "empty_cells8": f"{100 * scenes['cells8'].integrator()._plan.skip.fraction:.0f}",
            "read_strategy": integrator.read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--suffix", default="")


def measure_each(measure_one: Callable, settings: Iterable = TRANSFERS) -> list[dict]:
    """``measure_one(kind, volume, setting, n, view)`` for each CT of :data:`KINDS` (read
    once by ``load_volume``), each of ``settings`` (the transfers, or another column),
    :data:`OVERSAMPLINGS` and :data:`VIEWS`: the rows, each printed as it comes."""
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for kind in KINDS:
            _, volume = user_volume(Path(folder), kind, 256)
            for setting, n, view in itertools.product(settings, OVERSAMPLINGS, VIEWS):
                rows.append(measure_one(kind, volume, setting, n, view))
                print(rows[-1], flush=True)
    return rows


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = measure_each(lambda *configuration: measure(*configuration, run.args.repeats))
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               timing="mi_opacorr.timing, warm, branched/unrolled/cells4/cells8 round-robin")


if __name__ == "__main__":
    main()
