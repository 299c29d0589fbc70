"""The shaded march's sample loop and corner reuse against the plain unrolled unit step.

A unit step's N samples are unrolled in the ray-march loop's body (the per-voxel corrections
need all N at once); where the correction is per sample (``lacroute``, ``none``) they can
instead be taken one at a time in a loop of their own (:func:`mi_opacorr.march.sample_step`),
a loop body of one sample's reads and lighting instead of N. This script times, side by
side, ``loop`` (the sample loop forced wherever the correction allows, with the corner
reuse the plan takes), ``unrolled`` (the unrolled body with that reuse) and ``bare`` (the
unrolled body, nothing reused: :mod:`mi_opacorr.corner_cache`), on the user's path
(``load_volume``, the packed grid, the planner's read strategy), shaded (and gray at N = 5),
lacroute, 512^2, warm medians of ``--repeats`` interleaved renders, the first render (its
JIT compile) apart: the foot and the engine CTs of ``../shared/data`` under their ``window``
preset (early termination at 0.99) and 256^3 noise under a thin ramp (termination off),
views -z, +x and 30,20 (and, shaded, -z on the grid as stored, ``axis_twins`` off, as
grids whose re-stored copies do not fit ``lookup_memory`` are marched), N = 2, 3, 5.
``auto`` and ``auto_reuse`` say what the render plan takes by itself
(:func:`mi_opacorr.plans.shaded_plan`), ``auto_over_best`` its time over the fastest of the
three; ``identical``: the loop's image equals the unrolled one's bit for bit;
``reuse_max_difference``: the reuse's (the face shift's float rounding; 0 elsewhere).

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


#: The marches timed: (sample loop, corner reuse) each.
MARCHES = {"loop": (True, True), "unrolled": (False, True), "bare": (False, False)}


def measure(kind: str, volume, tf: str, transfer: str, n: int, view: str,
            repeats: int, twins: bool = True) -> dict:
    def load(loop: bool, reuse: bool) -> mi.Scene:
        scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                          correction="lacroute", oversampling=n,
                                          **tf_parameters(tf, max(volume.dims))))
        scene.integrator()._sample_loop = loop
        scene.integrator()._corner_reuse = reuse
        scene.integrator()._axis_twins = twins
        return scene

    scene = load(True, True)
    mi.render(scene)  # the planner's choices settled, as in the timed scenes
    with scene.integrator()._axis_views.along(scene.integrator(), camera_rays(scene)):
        auto = plans.render_plan(scene.integrator(), camera_rays(scene))
    with loop_forced():
        scenes = {name: load(*flags) for name, flags in MARCHES.items()}
        t = time_interleaved(scenes, repeats)
    ms = {name: 1e3 * t[name]["median"] for name in MARCHES}
    chosen = "loop" if auto.sample_loop else "unrolled"
    return {"data": kind, "dims": "x".join(map(str, volume.dims)), "tf": tf,
            "transfer": transfer, "oversampling": n, "view": view,
            "axis_twins": "on" if twins else "off",
            **{f"{name}_ms": f"{ms[name]:.1f}" for name in MARCHES},
            "loop_over_unrolled": f"{ms['loop'] / ms['unrolled']:.3f}",
            "unrolled_over_bare": f"{ms['unrolled'] / ms['bare']:.3f}",
            **{f"{name}_first_ms": f"{1e3 * t[name]['first']:.0f}" for name in MARCHES},
            "auto": "loop" if auto.sample_loop else "unrolled",
            "auto_reuse": auto.reuse or "none",
            "auto_over_best": f"{ms[chosen] / min(ms.values()):.3f}",
            "identical": bool(np.array_equal(t["loop"]["image"], t["unrolled"]["image"])),
            "reuse_max_difference": max_difference(t["unrolled"], t["bare"]),
            "read_strategy": scenes["loop"].integrator().read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def max_difference(a: dict, b: dict) -> str:
    """The largest pixel difference of two timed renders' images (the face shift's
    rounding; 0 elsewhere)."""
    return f"{np.abs(np.asarray(a['image']) - np.asarray(b['image'])).max():.1e}"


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
