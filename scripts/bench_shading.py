"""Cost of the shaded transfer function against the gray one: warm, interleaved, as ratios.

For each workload (CT scene at 512^2, Marschner–Lobb at 256^2) and N in {1, 5}: the gray
render and the shaded renders with gradient scheme 1 (``grid``: value + precomputed gradient
gathered per corner) and scheme 2 (``sample``: 7 trilinear lookups), each correction in
``--modes``, timed round-robin ``--repeats`` times after one compiling render (compile time
reported apart). Reported: median wall time and the ratio shaded / gray at equal mode and N
(issue #6's target: at most 2.5).

Outputs: figures/bench_shading.{csv,json}.

Usage: python scripts/bench_shading.py [--repeats 7] [--workloads engine512,foot512,ml256]
"""

from __future__ import annotations

import argparse
import time

NAME = "bench_shading"
WORKLOADS = {"ml256": ("marschner_lobb", 256), "engine512": ("engine", 512),
             "foot512": ("foot", 512), "lobster512": ("lobster", 512)}
TRANSFERS = {"gray": {"transfer": "gray"},
             "shaded_grid": {"transfer": "shaded", "gradient": "grid"},
             "shaded_sample": {"transfer": "shaded", "gradient": "sample"}}


def run(workloads, oversamplings, modes, repeats) -> list[dict]:
    import drjit as dr
    import mitsuba as mi

    from mi_opacorr.experiment import time_interleaved
    from mi_opacorr.scenes import ensure_marschner_lobb, scene_path

    ensure_marschner_lobb()
    rows = []
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        for workload in workloads:
            scene_name, resolution = WORKLOADS[workload]
            for n in oversamplings:
                for mode in modes:
                    scenes = {key: mi.load_file(str(scene_path(scene_name)),
                                                resolution=resolution, correction=mode,
                                                oversampling=n, **params)
                              for key, params in TRANSFERS.items()}
                    timings = time_interleaved(scenes, repeats)
                    gray = timings["gray"]["median"]
                    for key, t in timings.items():
                        rows.append({
                            "workload": workload, "oversampling": n, "mode": mode,
                            "transfer": key, "median_s": f"{t['median']:.5f}",
                            "min_s": f"{min(t['wall']):.5f}", "max_s": f"{max(t['wall']):.5f}",
                            "compile_s": f"{t['compile']:.4f}",
                            "ratio_to_gray": f"{t['median'] / gray:.3f}", "repeats": repeats,
                        })
                        print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--workloads", default="engine512,foot512,ml256")
    parser.add_argument("--oversamplings", default="1,5")
    parser.add_argument("--modes", default="lacroute,newman")
    args = parser.parse_args()
    import mi_opacorr
    from mi_opacorr.experiment import FIGURES, write_csv, write_sidecar

    mi_opacorr.set_variant("llvm_ad_rgb")
    start = time.perf_counter()
    rows = run(args.workloads.split(","), [int(x) for x in args.oversamplings.split(",")],
               args.modes.split(","), args.repeats)
    write_csv(FIGURES / f"{NAME}.csv", rows)
    write_sidecar(FIGURES / f"{NAME}.json", time.perf_counter() - start, repeats=args.repeats,
                  timing="wall time of mi.render + dr.eval, warm, round-robin over transfer "
                  "functions; compile measured on the first render")


if __name__ == "__main__":
    main()
