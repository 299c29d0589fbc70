"""Cost of a reverse-mode pass (path replay) against the primal render, as N grows.

Marschner–Lobb 64^3 at 256^2 (the ML scene, gray, termination off so every ray marches the
whole box), lacroute and newman, N in {1, 2, 5, 10, 20}; and lacroute at N = 5 on ML grids
of 32^3 and 128^3 (32 and 128 steps per ray: memory against ray length). Each
configuration runs in its own process (peak memory is a per-process high-water mark; the
volumes are written beforehand, so their generation is not counted): warm primal renders, then
warm reverse passes (``dr.backward`` of the image sum with respect to the grid data; each
includes the primal pass that path replay needs). Reported: median warm times, the reverse /
primal time ratio, and the process's peak resident memory after the primal renders and after
the reverse passes. Path replay differentiates one voxel at a time, so the reverse pass
should need memory independent of N; AD through a recorded loop would keep every sample's
intermediate values (N x steps x pixels).

Outputs: figures/bench_adjoint.{csv,json}.

Usage: python scripts/bench_adjoint.py [--resolution 256] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import drjit as dr
import mitsuba as mi

from mi_opacorr import harness
from mi_opacorr.scenes import ensure_marschner_lobb, scene_path

NAME = "bench_adjoint"
MODES = ("lacroute", "newman")
OVERSAMPLINGS = (1, 2, 5, 10, 20)
#: Ray length: ML grids of these sizes at N = 5 (the steps per ray grow with the grid).
GRIDS = (32, 64, 128)
GRID_N = 5


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def child(mode: str, n: int, resolution: int, repeats: int, grid: int = 64) -> dict:


    volume = ensure_marschner_lobb(grid)
    scene = mi.load_file(str(scene_path("marschner_lobb")), resolution=resolution,
                         correction=mode, oversampling=n, termination_threshold=1,
                         volume=str(volume))

    def primal() -> None:
        dr.eval(mi.render(scene))

    params = mi.traverse(scene)
    key = "integrator.volume.data"

    def reverse() -> None:
        dr.enable_grad(params[key])
        params.update()
        dr.backward(dr.sum(mi.render(scene, params), axis=None))
        dr.eval(dr.grad(params[key]))
        dr.disable_grad(params[key])
        params.update()

    def timed(fn) -> list[float]:
        out = []
        for _ in range(repeats + 1):  # the first call compiles
            start = time.perf_counter()
            fn()
            out.append(time.perf_counter() - start)
        return out

    primal_times = timed(primal)
    rss_primal = peak_rss_mb()
    reverse_times = timed(reverse)
    rss_reverse = peak_rss_mb()
    return {"mode": mode, "oversampling": n, "grid": grid,
            "primal_s": statistics.median(primal_times[1:]),
            "reverse_s": statistics.median(reverse_times[1:]),
            "primal_first_s": primal_times[0], "reverse_first_s": reverse_times[0],
            "peak_rss_primal_mb": rss_primal, "peak_rss_reverse_mb": rss_reverse}


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--child", nargs=3, metavar=("MODE", "N", "GRID"),
                        help=argparse.SUPPRESS)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]), args.resolution,
                               args.repeats, int(args.child[2]))))
        return
    for grid in GRIDS:
        ensure_marschner_lobb(grid)
    rows = []
    configs = [(mode, n, 64) for mode in MODES for n in OVERSAMPLINGS] + [
        ("lacroute", GRID_N, grid) for grid in GRIDS if grid != 64]
    for mode, n, grid in configs:
        out = subprocess.run([sys.executable, __file__, "--child", mode, str(n), str(grid),
                              "--resolution", str(args.resolution),
                              "--repeats", str(args.repeats), "--variant", args.variant],
                             check=True, capture_output=True, text=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append({"mode": mode, "oversampling": n, "grid": grid,
                     "steps_per_ray": grid,
                     "primal_ms": f"{1e3 * r['primal_s']:.1f}",
                     "reverse_ms": f"{1e3 * r['reverse_s']:.1f}",
                     "reverse_over_primal": f"{r['reverse_s'] / r['primal_s']:.2f}",
                     "reverse_first_call_ms": f"{1e3 * r['reverse_first_s']:.0f}",
                     "peak_rss_primal_mb": f"{r['peak_rss_primal_mb']:.0f}",
                     "peak_rss_reverse_mb": f"{r['peak_rss_reverse_mb']:.0f}"})
        print(rows[-1], flush=True)
    run.finish(rows, resolution=args.resolution, repeats=args.repeats,
                  scene="marschner_lobb 64^3 (and 32^3, 128^3 at N=5), gray, termination off",
                  reverse="dr.backward of the image sum w.r.t. the grid data, incl. its primal")


if __name__ == "__main__":
    main()
