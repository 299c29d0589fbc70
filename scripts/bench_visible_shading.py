"""Shaded samples lit only where visible against every sample lit.

A shaded sample's gradient (8 gradient words) and its Blinn–Phong lighting are wasted where
its opacity is 0: it adds exactly nothing. Where the grid reads a sample's value first
(:meth:`mi_opacorr.grid.Grid.reads_value_first`: the packed words with their gradient
words, nothing reused from the last cell) the classifier reads the gradient and lights the
sample inside a symbolic ``if`` on ``a > 0``, which a packet whose samples are all
transparent jumps over (:func:`mi_opacorr.classification.classifier`'s ``lazy``). This
script times the two side by side (``visible``: the render's own choice; ``every``:
``_lazy_shading`` off) on the user's path (``load_volume``, the packed grid, the planner's
read strategy), lacroute, 512^2, warm medians of ``--repeats`` interleaved renders (the
first render, its JIT compile, apart): the CTs of ``../shared/data`` shaded under their
``window`` preset (early termination at 0.99) and under bench_user_path's thin ramp
(termination off), N = 1, 2, 5, views -z, +x and 30,20. ``lazy`` says whether the render
took the branch (where it reuses the last cell's corners, along the axes at N >= 2, it does
not, and both columns time the same march: a measure of the run's noise); ``identical``:
the two images equal bit for bit.

Outputs: figures/bench_visible_shading{suffix}.{csv,json}.

Usage: python scripts/bench_visible_shading.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np
from bench_skip_branch import RESOLUTION, configure, measure_each
from bench_user_path import opacity_scale

from mi_opacorr import cpu, harness
from mi_opacorr.grid import Grid
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_visible_shading"
#: bench_user_path's thin ramp at 256^3: opacity 0 -> opacity_scale(256) over 0 .. 255,
#: termination off; the window preset with its early termination.
TRANSFER_FUNCTIONS = {
    "thin ramp": {"termination_threshold": 1.0, "max_value": 255.0 / opacity_scale(256)},
    "window": {"transfer_function": "window"}}


def lazy_taken(scene: mi.Scene) -> bool:
    """Whether a render of ``scene`` reads its samples' values first (the lazy branch)."""
    taken = []
    first = Grid.value_then_gradient
    Grid.value_then_gradient = lambda *args: taken.append(1) or first(*args)
    try:
        mi.render(scene)
    finally:
        Grid.value_then_gradient = first
    return bool(taken)


def measure(kind: str, volume, tf: str, n: int, view: str, repeats: int) -> dict:
    def load(lazy: bool) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer="shaded",
                                          correction="lacroute", oversampling=n,
                                          **TRANSFER_FUNCTIONS[tf]))
        scene.integrator()._lazy_shading = lazy
        return scene

    scenes = {"visible": load(True), "every": load(False)}
    t = time_interleaved(scenes, repeats)  # its first renders settle the planner's choices
    ms = {name: 1e3 * t[name]["median"] for name in scenes}
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": tf,
            "oversampling": n, "view": view, "lazy": lazy_taken(scenes["visible"]),
            **{f"{name}_ms": f"{ms[name]:.1f}" for name in scenes},
            "every_over_visible": f"{ms['every'] / ms['visible']:.3f}",
            **{f"{name}_first_ms": f"{1e3 * t[name]['first']:.0f}" for name in scenes},
            "identical": bool(np.array_equal(t["visible"]["image"], t["every"]["image"])),
            "read_strategy": scenes["visible"].integrator().read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = measure_each(lambda *configuration: measure(*configuration, run.args.repeats),
                        TRANSFER_FUNCTIONS)
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               timing="mi_opacorr.timing, warm, visible/every round-robin")


if __name__ == "__main__":
    main()
