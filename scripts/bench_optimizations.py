"""What each speed choice of the ray loop buys, and the Dr.Jit render against its numpy twin.

Marschner–Lobb 64^3, 512^2 orthographic view along -z (every ray crosses 64 voxels),
lacroute at N = 5, gray transfer function. Each optimization is switched off on its own,
timed warm and interleaved with the baseline (medians of ``--repeats``; the first render,
which compiles, is reported apart):

- ``no_termination``: early ray termination off (``termination_threshold = 1``);
- ``volume_eval``: the trilinear lookups through Mitsuba's ``gridvolume.eval_1`` (one
  interaction per sample) instead of our own 8 gathers on the flat array;
- ``evaluated_loop``: Dr.Jit's evaluated loops (``JitFlag.SymbolicLoops`` off): one kernel
  launch per unit step with the loop state in memory, instead of one kernel per render;
- ``precise_pow``: lacroute's ``1 - (1 - a)^(1/N)`` by Dr.Jit's ``log``/``exp``
  (``corrections.correct_lacroute_precise``, registered as a correction) instead of the short
  polynomials of :mod:`mi_opacorr.fastmath`.

Nominal throughput counts 512^2 x 64 x N ray samples (termination makes the real count
smaller). The same rays at 256^2 are then cast by the float64 numpy reference
(:func:`mi_opacorr.twin.render_rays`, the tests' twin of the integrator) and by the
integrator (warm); the ratio is the target "Dr.Jit at least 100x numpy". Each image is also
compared with the baseline's (max abs difference), so the speed-ups change nothing visible.

Outputs: figures/bench_optimizations.{csv,json}.

Usage: python scripts/bench_optimizations.py [--repeats 5]
"""

from __future__ import annotations

import contextlib
import statistics
import time
import types

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import corrections, harness
from mi_opacorr import twin as reference
from mi_opacorr.grid import volume_to_local
from mi_opacorr.scenes import camera_rays, default_scene
from mi_opacorr.timing import timed_render

NAME = "bench_optimizations"
GRID = 64
RESOLUTION = 512
REFERENCE_RESOLUTION = 256
N = 5
CONFIGS = ("baseline", "no_termination", "volume_eval", "evaluated_loop", "precise_pow")


def volume_eval_trilinear(grid):
    """A ``Grid.trilinear`` that asks the gridvolume plugin (same convention, clamped)."""

    to_world = np.linalg.inv(grid.to_local)
    resolution = grid.resolution

    def trilinear(self, data, g, width=1):
        local = [(g[i] + 0.5) / resolution[i] for i in range(3)]
        it = dr.zeros(mi.Interaction3f)
        it.p = mi.Point3f(*(sum(float(to_world[r, c]) * local[c] for c in range(3))
                            + float(to_world[r, 3]) for r in range(3)))
        return self.volume.eval_1(it)

    return types.MethodType(trilinear, grid)


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--repeats", type=int,
                                                                default=5))
    args = run.args
    corrections.register_correction("lacroute_precise", corrections.correct_lacroute_precise)
    def scene(resolution=RESOLUTION, correction="lacroute", **kw):
        return mi.load_dict(default_scene(resolution=resolution, grid=GRID,
                                          correction=correction, oversampling=N, **kw))

    scenes = {"baseline": scene(), "no_termination": scene(termination_threshold=1.0),
              "volume_eval": scene(), "evaluated_loop": scene(),
              "precise_pow": scene(correction="lacroute_precise")}
    integrator = scenes["volume_eval"].integrator()
    integrator.grid.trilinear = volume_eval_trilinear(integrator.grid)

    def context(key):
        if key == "evaluated_loop":
            return dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, False)
        return contextlib.nullcontext()

    def render(key) -> tuple[np.ndarray, float]:
        with context(key):
            image, wall, _, _ = timed_render(scenes[key])
            return image, wall

    first, images, times = {}, {}, {k: [] for k in CONFIGS}
    for key in CONFIGS:
        image, first[key] = render(key)
        images[key] = np.array(image)
    for _ in range(args.repeats):
        for key in CONFIGS:
            times[key].append(render(key)[1])
    median = {k: statistics.median(v) for k, v in times.items()}
    samples = RESOLUTION**2 * GRID * N
    rows = [{"config": key, "median_ms": f"{1e3 * median[key]:.1f}",
             "over_baseline": f"{median[key] / median['baseline']:.2f}",
             "nominal_msamples_per_s": f"{samples / median[key] / 1e6:.0f}",
             "first_render_ms": f"{1e3 * first[key]:.0f}",
             "max_abs_difference": f"{np.abs(images[key] - images['baseline']).max():.2e}"}
            for key in CONFIGS]

    # The float64 numpy twin on the same rays (small image: it is slow).
    small = scene(resolution=REFERENCE_RESOLUTION)
    origins, directions, shape = camera_rays(small)
    it = small.integrator()
    grid = reference.Grid(np.asarray(mi.traverse(it.volume)["data"], np.float64)[..., 0],
                          volume_to_local(it.volume))
    t0 = time.perf_counter()
    want, _ = reference.render_rays(grid, origins, directions, max_value=it.max_value,
                                    unit_step=it.unit_step, correction="lacroute",
                                    oversampling=N,
                                    termination_threshold=it.termination_threshold)
    numpy_s = time.perf_counter() - t0
    timed_render(small)  # compile
    runs = [timed_render(small) for _ in range(args.repeats)]
    jit_s = statistics.median(r[1] for r in runs)
    got = np.array(runs[-1][0])[..., 0].ravel()
    small_samples = REFERENCE_RESOLUTION**2 * GRID * N
    rows.append({"config": f"numpy float64 reference, {REFERENCE_RESOLUTION}^2",
                 "median_ms": f"{1e3 * numpy_s:.1f}",
                 "over_baseline": f"{numpy_s / jit_s:.0f}x the Dr.Jit render",
                 "nominal_msamples_per_s": f"{small_samples / numpy_s / 1e6:.1f}",
                 "first_render_ms": "",
                 "max_abs_difference": f"{np.abs(got - want).max():.2e}"})
    rows.append({"config": f"Dr.Jit, same {REFERENCE_RESOLUTION}^2 rays",
                 "median_ms": f"{1e3 * jit_s:.2f}", "over_baseline": "",
                 "nominal_msamples_per_s": f"{small_samples / jit_s / 1e6:.0f}",
                 "first_render_ms": "", "max_abs_difference": ""})
    for r in rows:
        print(r, flush=True)
    run.finish(rows, grid=GRID, resolution=RESOLUTION, oversampling=N, correction="lacroute",
                  repeats=args.repeats, numpy_over_drjit=numpy_s / jit_s,
                  nominal_samples=samples)


if __name__ == "__main__":
    main()
