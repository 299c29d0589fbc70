"""What a frame costs besides its kernels, and the image developed in the march's kernel.

A window preset's gray frame of a CT takes 10-40 ms at 512^2, and not all of it is the
march: the host traces the march in Python (Dr.Jit records the loop body's operations, then
finds the compiled kernel by its hash), waits for the camera rays' kernel and for the plan's
read back (which axis the rays run along), and launches the kernels. The tiled render
records the march once (dr.freeze, :mod:`mi_opacorr.frozen_march`) and replays it while
nothing the trace reads changes. This script measures what is left on the user's path
(``load_volume``, the packed grid, the planner's read strategy), lacroute, 512^2, warm
medians of ``--repeats`` interleaved renders: the CTs of ``../shared/data`` under their
``window`` preset, gray and shaded, N = 1, 2, 5, views -z, +x and 30,20. Per frame:
``wall_ms``, ``kernel_ms`` (the JIT kernels' execution time from Dr.Jit's kernel history)
and ``host_ms`` (wall minus kernels: the time no kernel runs) and its share of the frame.

Side by side with it: the march traced every frame (``traced``: the frozen march off;
``traced_ms``, ``traced_host_ms``, ``traced_over_frozen``), and the image developed from the
block by a kernel after the march (``after``: ``_develop_in_march`` off,
:func:`mi_opacorr.wavefront.develop`) against the image scattered by the march's own kernel
(:func:`mi_opacorr.wavefront.developed_each_pixel`, the default), and the frozen march
walking the integrator's state every frame (``walked``: the walk's memo off,
:class:`mi_opacorr.frozen_march.StateMemo`; ``walked_ms``, ``walked_host_ms``,
``walked_over_frozen``), and the camera rays gathered into the tiled order by a kernel of
their own (``gathered``: ``_rays_scattered`` off) against their scatter in the camera
rays' kernel (:func:`mi_opacorr.wavefront.scattered`, the default; ``gathered_ms``,
``gathered_over_scattered``). ``identical``: the five images equal bit for bit.

Outputs: figures/bench_frame_cost{suffix}.{csv,json}.

Usage: python scripts/bench_frame_cost.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import statistics

import mitsuba as mi
import numpy as np
from bench_skip_branch import RESOLUTION, configure, measure_each

from mi_opacorr import cpu, harness
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_frame_cost"


def measure(kind: str, volume, transfer: str, n: int, view: str, repeats: int) -> dict:
    def load(develop_in_march: bool, frozen: bool, keep_walk: bool = True,
             rays_scattered: bool = True) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          transfer_function="window"))
        scene.integrator()._develop_in_march = develop_in_march
        scene.integrator()._frozen_march.enabled = frozen
        scene.integrator()._frozen_march._state.keep = keep_walk
        scene.integrator()._rays_scattered = rays_scattered
        return scene

    scenes = {"frozen": load(True, True), "after": load(False, True),
              "traced": load(True, False), "walked": load(True, True, keep_walk=False),
              "gathered": load(True, True, rays_scattered=False)}
    t = time_interleaved(scenes, repeats)
    own, traced = t["frozen"], t["traced"]
    wall, own_host = 1e3 * own["median"], host_ms(own)
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": "window",
            "transfer": transfer, "oversampling": n, "view": view,
            "wall_ms": f"{wall:.1f}", "kernel_ms": f"{1e3 * statistics.median(own['kernel']):.1f}",
            "host_ms": f"{own_host:.1f}", "host_share": f"{own_host / wall:.3f}",
            "traced_ms": f"{1e3 * traced['median']:.1f}",
            "traced_host_ms": f"{host_ms(traced):.1f}",
            "traced_over_frozen": f"{traced['median'] / own['median']:.3f}",
            "walked_ms": f"{1e3 * t['walked']['median']:.1f}",
            "walked_host_ms": f"{host_ms(t['walked']):.1f}",
            "walked_over_frozen": f"{t['walked']['median'] / own['median']:.3f}",
            "gathered_ms": f"{1e3 * t['gathered']['median']:.1f}",
            "gathered_over_scattered": f"{t['gathered']['median'] / own['median']:.3f}",
            "after_ms": f"{1e3 * t['after']['median']:.1f}",
            "after_over_in_march": f"{t['after']['median'] / own['median']:.3f}",
            "identical": all(np.array_equal(own["image"], t[k]["image"])
                             for k in ("after", "traced", "walked", "gathered")),
            "recordings": scenes["frozen"].integrator()._frozen_march.recordings,
            "read_strategy": scenes["frozen"].integrator().read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def host_ms(timing: dict) -> float:
    """The median time no kernel runs in a frame (wall minus kernels), ms."""
    return 1e3 * statistics.median([w - k for w, k in zip(timing["wall"], timing["kernel"],
                                                           strict=True)])


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = measure_each(lambda *configuration: measure(*configuration, run.args.repeats))
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               timing="mi_opacorr.timing, warm, frozen/after/traced/walked/gathered round-robin")


if __name__ == "__main__":
    main()
