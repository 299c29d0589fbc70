"""Trace-time specialization made visible: the ray-march kernel of each configuration.

Renders the default scene (Marschner–Lobb, 16^2) once per correction mode and N in {1, 5}
(and with termination off) and records, from Dr.Jit's kernel history, how many JIT kernels
ran over the image and the operation count and hash of the ray-march kernel. With N = 1 every
mode traces the same kernel (no correction code); at N = 5 each mode adds only its own
arithmetic. Equal hashes mean identical kernels (and images).

Outputs: figures/kernel_sizes.{csv,json}.

Usage: python scripts/kernel_sizes.py [--variant llvm_ad_rgb]
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.scenes import default_scene
from mi_opacorr.timing import march_kernels

NAME = "kernel_sizes"
RESOLUTION = 16


def march_kernel(scene) -> tuple[int, dict]:
    """(number of ray-march kernels over the image, the first of them) of one render (the
    tiled ray order launches the camera rays in a kernel of their own first)."""
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        dr.eval(mi.render(scene))
        kernels = march_kernels(dr.kernel_history(), RESOLUTION * RESOLUTION)
    return len(kernels), kernels[0]


def main() -> None:
    run = harness.start(NAME, __doc__)
    rows = []
    configs = [(m, n, 0.99) for n in (1, 5) for m in CORRECTIONS] + [("none", 5, 1.0)]
    for mode, n, threshold in configs:
        scene = mi.load_dict(default_scene(resolution=RESOLUTION, correction=mode,
                                           oversampling=n, termination_threshold=threshold))
        count, kernel = march_kernel(scene)
        rows.append({"mode": mode, "oversampling": n, "termination_threshold": threshold,
                     "march_kernels": count, "operations": kernel["operation_count"],
                     "hash": kernel["hash"]})
        print(rows[-1])
    run.finish(rows, resolution=RESOLUTION)


if __name__ == "__main__":
    main()
