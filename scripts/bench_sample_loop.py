"""The shaded march's sample loop against the unrolled unit step, side by side.

A unit step's N samples are unrolled in the ray-march loop's body (the per-voxel corrections
need all N at once); where the correction is per sample (``lacroute``, ``none``) they can
instead be taken one at a time in a loop of their own (:func:`mi_opacorr.march.sample_step`),
a loop body of one sample's reads and lighting instead of N. This script times both on
the user's path (``load_volume``, the packed grid, the planner's read strategy), shaded (and
gray at N = 5), lacroute, 512^2, warm medians of ``--repeats`` interleaved renders, the
first render (its JIT compile) apart: the foot and the engine CTs of ``../shared/data``
under their ``window`` preset (early termination at 0.99) and 256^3 noise under a thin ramp
(termination off), views -z, +x and 30,20 (and, shaded, -z on the grid as stored,
``axis_twins`` off: no axis-view twin, so nothing reused along z), N = 2, 3, 5.
``loop`` is forced wherever the
correction allows (also where the render reuses the last cell's faces or corners);
``auto`` says what the render plan takes by itself
(:func:`mi_opacorr.plans.takes_sample_loop`). ``loop_over_unrolled`` < 1: the loop is
faster. The images are compared (``identical``: bit for bit).

Outputs: figures/bench_sample_loop{suffix}.{csv,json}.

Usage: python scripts/bench_sample_loop.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import contextlib
import copy
import tempfile
from pathlib import Path

import mitsuba as mi
import numpy as np
from bench_user_path import opacity_scale, user_volume

from mi_opacorr import cpu, harness, plans, wavefront
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_sample_loop"
RESOLUTION = (512, 512)
SIZE = 256  # the noise volume's; the CTs come at their own
VIEWS = ("-z", "+x", "30,20")
#: (data, transfer function): the CTs under their window preset, noise under the thin ramp.
VOLUMES = (("foot", "window"), ("engine", "window"), ("random", "thin ramp"))
#: (transfer, N) measured.
CONFIGS = (("shaded", 2), ("shaded", 3), ("shaded", 5), ("gray", 5))


def tf_parameters(tf: str, size: int) -> dict:
    if tf == "window":
        return {"transfer_function": "window"}
    return {"termination_threshold": 1.0, "max_value": 255.0 / opacity_scale(size)}


@contextlib.contextmanager
def loop_forced():
    """Within: the sample loop wherever the correction is per sample, whatever the view,
    the transfer or the reuse (``_sample_loop`` False still turns it off)."""
    render_plan = plans.render_plan

    def forced(integrator, ray):
        plan = copy.copy(render_plan(integrator, ray))
        plan.sample_loop = integrator._sample_loop and plan.correct_sample is not None
        return plan

    plans.render_plan = forced
    try:
        yield
    finally:
        plans.render_plan = render_plan


def camera_rays(scene) -> mi.Ray3f:
    _, _, ray, _, _ = wavefront.camera_rays(scene, scene.sensors()[0], 0, 1, [])
    return mi.Ray3f(ray)


def measure(kind: str, volume, tf: str, transfer: str, n: int, view: str,
            repeats: int, twins: bool = True) -> dict:
    def load(loop: bool) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          **tf_parameters(tf, max(volume.dims))))
        scene.integrator()._sample_loop = loop
        scene.integrator()._axis_twins = twins
        return scene

    scene = load(True)
    mi.render(scene)  # the planner's choices settled, as in the timed scenes
    auto = plans.render_plan(scene.integrator(), camera_rays(scene)).sample_loop
    with loop_forced():
        scenes = {loop: load(loop) for loop in (True, False)}
        t = time_interleaved(scenes, repeats)
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": tf,
            "transfer": transfer, "oversampling": n, "view": view,
            "axis_twins": "on" if twins else "off",
            "unrolled_ms": f"{1e3 * t[False]['median']:.1f}",
            "loop_ms": f"{1e3 * t[True]['median']:.1f}",
            "loop_over_unrolled": f"{t[True]['median'] / t[False]['median']:.3f}",
            "unrolled_first_ms": f"{1e3 * t[False]['first']:.0f}",
            "loop_first_ms": f"{1e3 * t[True]['first']:.0f}",
            "auto": "loop" if auto else "unrolled",
            "identical": bool(np.array_equal(t[True]["image"], t[False]["image"])),
            "read_strategy": scenes[True].integrator().read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for kind, tf in VOLUMES:
            _, volume = user_volume(Path(folder), kind, SIZE)
            for transfer, n in CONFIGS:
                runs = [(view, True) for view in VIEWS]
                if transfer == "shaded":
                    runs.append(("-z", False))
                for view, twins in runs:
                    rows.append(measure(kind, volume, tf, transfer, n, view, run.args.repeats,
                                        twins))
                    print(rows[-1], flush=True)
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               timing="mi_opacorr.timing, warm, loop/unrolled round-robin")


if __name__ == "__main__":
    main()
