"""Trace-time specialization made visible: the ray-march kernel of each configuration.

Renders the default scene (Marschner–Lobb, 16^2) once per correction mode and N in {1, 5}
(and with termination off) and records, from Dr.Jit's kernel history, how many JIT kernels
ran over the image and the operation count and hash of the ray-march kernel. With N = 1 every
mode traces the same kernel (no correction code); at N = 5 each mode adds only its own
arithmetic.

Outputs: figures/kernel_sizes.{csv,json}.

Usage: python scripts/kernel_sizes.py
"""

from __future__ import annotations

import time

MODES = ("none", "lacroute", "newman", "exact", "geometric")
RESOLUTION = 16


def main() -> None:
    import drjit as dr
    import mitsuba as mi

    import mi_opacorr
    from mi_opacorr.experiment import FIGURES, write_csv, write_sidecar
    from mi_opacorr.scenes import default_scene

    mi_opacorr.set_variant("llvm_ad_rgb")
    start = time.perf_counter()
    rows = []
    configs = [(m, n, 0.99) for n in (1, 5) for m in MODES] + [("none", 5, 1.0)]
    for mode, n, threshold in configs:
        scene = mi.load_dict(default_scene(resolution=RESOLUTION, correction=mode,
                                           oversampling=n, termination_threshold=threshold))
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            dr.eval(mi.render(scene))
            kernels = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT
                       and k["size"] == RESOLUTION * RESOLUTION]
        rows.append({"mode": mode, "oversampling": n, "termination_threshold": threshold,
                     "march_kernels": len(kernels),
                     "operations": kernels[0]["operation_count"], "hash": kernels[0]["hash"]})
        print(rows[-1])
    write_csv(FIGURES / "kernel_sizes.csv", rows)
    write_sidecar(FIGURES / "kernel_sizes.json", time.perf_counter() - start,
                  resolution=RESOLUTION)


if __name__ == "__main__":
    main()
