"""What a frame costs besides its kernels, and the image developed in the march's kernel.

A window preset's gray frame of a CT takes 10-40 ms at 512^2, and not all of it is the
march: the host traces the march in Python every frame (Dr.Jit records the loop body's
operations, then finds the compiled kernel by its hash), waits for the camera rays' kernel
and for the plan's read back (which axis the rays run along), and launches the kernels. This
script measures that share on the user's path (``load_volume``, the packed grid, the
planner's read strategy), lacroute, 512^2, warm medians of ``--repeats`` interleaved renders:
the CTs of ``../shared/data`` under their ``window`` preset, gray and shaded, N = 1, 2, 5,
views -z, +x and 30,20. Per frame: ``wall_ms``, ``kernel_ms`` (the JIT kernels' execution
time from Dr.Jit's kernel history) and ``host_ms`` (wall minus kernels: the time no kernel
runs, what a frozen march, dr.freeze, could take away at most) and its share of the frame.

It also times the tiled render's image scattered by the march's own kernel
(``in_march``: :func:`mi_opacorr.wavefront.developed_each_pixel`, the default) against the
image developed from the block by a kernel after the march (``after``: ``_develop_in_march``
off, :func:`mi_opacorr.wavefront.develop`), side by side; ``identical``: their images equal
bit for bit.

Outputs: figures/bench_frame_cost{suffix}.{csv,json}.

Usage: python scripts/bench_frame_cost.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import statistics

import mitsuba as mi
import numpy as np
from bench_skip_branch import RESOLUTION, measure_each

from mi_opacorr import cpu, harness
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_frame_cost"


def measure(kind: str, volume, transfer: str, n: int, view: str, repeats: int) -> dict:
    def load(develop_in_march: bool) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          transfer_function="window"))
        scene.integrator()._develop_in_march = develop_in_march
        return scene

    scenes = {"in_march": load(True), "after": load(False)}
    t = time_interleaved(scenes, repeats)
    own = t["in_march"]
    wall = 1e3 * own["median"]
    kernel = 1e3 * statistics.median(own["kernel"])
    host = 1e3 * statistics.median([w - k for w, k in zip(own["wall"], own["kernel"], strict=True)])
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": "window",
            "transfer": transfer, "oversampling": n, "view": view,
            "wall_ms": f"{wall:.1f}", "kernel_ms": f"{kernel:.1f}", "host_ms": f"{host:.1f}",
            "host_share": f"{host / wall:.3f}",
            "in_march_ms": f"{wall:.1f}", "after_ms": f"{1e3 * t['after']['median']:.1f}",
            "after_over_in_march": f"{t['after']['median'] / own['median']:.3f}",
            "identical": bool(np.array_equal(own["image"], t["after"]["image"])),
            "read_strategy": scenes["in_march"].integrator().read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = measure_each(lambda *configuration: measure(*configuration, run.args.repeats))
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               timing="mi_opacorr.timing, warm, in_march/after round-robin")


if __name__ == "__main__":
    main()
