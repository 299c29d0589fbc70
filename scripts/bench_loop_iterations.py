"""How many loop iterations a frame's packets run, against the unit steps their rays need.

A packet of the CPU's vector lanes (8 on AVX2, 16 on AVX-512) runs the march's loop until
its last lane is done, so a ray shorter than its packet's longest idles for the difference,
and a packet whose rays all miss the visible box runs none. This script counts, on the
user's path (``load_volume``, the packed grid, the planner's read strategy), lacroute,
512^2, gray, the CTs of ``../shared/data`` under their ``window`` preset (early termination
at 0.99), N = 1, 2, 5, views -z, +x and 30,20: each ray's loop iterations (one a unit step
or a skip over empty macro cells) by a counter the instrumented march adds to, wrapping
:func:`mi_opacorr.march.voxel_step` (one traced frame; the packets as the tiled render
marches them, consecutive lanes of the tiled order). The counts do not depend on the
machine's speed, only on its vector width.

Per configuration: ``live_packets``, the share of packets that run at least one iteration;
``steps_per_live_ray``, the mean iterations of a ray that runs any, ``sampled_per_live_ray``
the ones that advance by one unit step (a skip of exactly one step counts here too);
``packet_steps``, the mean iterations of a live packet (its longest lane's); ``utilization``,
the lanes' iterations over the packets' (lanes x packet_steps): the share of the loop's
lane-iterations that do a ray's work. ``identical``: the instrumented image equals the
plain render's bit for bit.

Outputs: figures/bench_loop_iterations{suffix}.{csv,json}.

Usage: python scripts/bench_loop_iterations.py [--suffix _zen3]
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
from bench_skip_branch import RESOLUTION, measure_each

from mi_opacorr import cpu, harness, march
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_loop_iterations"

#: The counters of the frame being traced: per ray, its iterations and its unit steps.
COUNTERS: dict = {}


def counting(voxel_step):
    """``voxel_step`` that adds each active lane's iteration to :data:`COUNTERS`."""
    def counted(plan, classify, opacity, seg, k, *state):
        out = voxel_step(plan, classify, opacity, seg, k, *state)
        lane, one = COUNTERS["lane"], mi.UInt32(1)
        dr.scatter_reduce(dr.ReduceOp.Add, COUNTERS["iterations"], one, lane)
        sampled = dr.select(out[3] - k == 1, one, mi.UInt32(0))
        dr.scatter_reduce(dr.ReduceOp.Add, COUNTERS["sampled"], sampled, lane)
        return out
    return counted


def counting_primal(primal):
    """``primal`` with fresh counters for its rays."""
    def counted(plan, classify, opacity, sampler, ray, active, *args, **kwargs):
        width = dr.width(ray.o.x)
        COUNTERS.update(lane=dr.arange(mi.UInt32, width),
                        iterations=dr.zeros(mi.UInt32, width), sampled=dr.zeros(mi.UInt32, width))
        return primal(plan, classify, opacity, sampler, ray, active, *args, **kwargs)
    return counted


def measure(kind: str, volume, transfer: str, n: int, view: str) -> dict:
    def render(instrumented: bool) -> np.ndarray:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          transfer_function="window"))
        scene.integrator()._frozen_march.enabled = False  # traced: the counters are its own
        if not instrumented:
            return np.asarray(mi.render(scene))
        plain = march.voxel_step, march.primal
        march.voxel_step, march.primal = counting(plain[0]), counting_primal(plain[1])
        try:
            return np.asarray(mi.render(scene))
        finally:
            march.voxel_step, march.primal = plain

    identical = np.array_equal(render(True), render(False))
    lanes = cpu.cpu_facts()["vector_lanes"]
    steps = np.asarray(COUNTERS["iterations"]).astype(np.int64)
    sampled = np.asarray(COUNTERS["sampled"]).astype(np.int64)
    whole = len(steps) // lanes * lanes
    packets = steps[:whole].reshape(-1, lanes).max(axis=1)
    live, live_rays = packets > 0, steps > 0
    if not live.any():
        raise SystemExit(f"bench_loop_iterations: {kind} N = {n} {view} ran no counted step "
                         "(its march took another loop than march.voxel_step)")
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": "window",
            "transfer": transfer, "oversampling": n, "view": view, "lanes": lanes,
            "rays": len(steps), "live_packets": f"{live.mean():.3f}",
            "steps_per_live_ray": f"{steps[live_rays].mean():.2f}",
            "sampled_per_live_ray": f"{sampled[live_rays].mean():.2f}",
            "packet_steps": f"{packets[live].mean():.2f}",
            "utilization": f"{steps[:whole].sum() / (lanes * packets.sum()):.3f}",
            "identical": identical, "cpu": cpu.describe()}


def configure(parser) -> None:
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = measure_each(measure, settings=("gray",))
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               counted="mi_opacorr.march.voxel_step wrapped, one traced frame")


if __name__ == "__main__":
    main()
