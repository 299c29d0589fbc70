"""Render-time benchmark of the corrections: warm, interleaved, repeated, as ratios.

For each workload (scene, image size) and oversampling N, every correction mode is rendered
once to compile (compile time and first-render time recorded apart), then all modes are timed
round-robin ``--repeats`` times, so machine noise hits them alike. Reported per configuration:
the median, min and max wall time of ``mi.render`` + evaluation (Python tracing included:
a user pays it on every call), the median kernel execution time from Dr.Jit's kernel history,
and each mode's ratio to lacroute at the same N.

Outputs: figures/bench_render.{csv,json,png}.

Usage: python scripts/bench_render.py [--quick] [--repeats 7] [--workloads ml256,ml512,engine512]
"""

from __future__ import annotations

import argparse
import statistics
import time

NAME = "bench_render"
MODES = ("none", "lacroute", "newman", "exact", "geometric")
WORKLOADS = {
    "ml256": ("marschner_lobb", 256),
    "ml512": ("marschner_lobb", 512),
    "engine512": ("engine", 512),
    "foot512": ("foot", 512),
}
OVERSAMPLINGS = (1, 2, 3, 5, 8, 10, 16)


def run(workloads, oversamplings, repeats, modes=MODES) -> list[dict]:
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
                scenes = {m: mi.load_file(str(scene_path(scene_name)), resolution=resolution,
                                          correction=m, oversampling=n) for m in modes}
                timings = time_interleaved(scenes, repeats)
                base = timings["lacroute"]["median"] if "lacroute" in timings else None
                for m in modes:
                    t = timings[m]
                    rows.append({
                        "workload": workload, "oversampling": n, "mode": m,
                        "median_s": f"{t['median']:.5f}", "min_s": f"{min(t['wall']):.5f}",
                        "max_s": f"{max(t['wall']):.5f}",
                        "kernel_median_s": f"{statistics.median(t['kernel']):.5f}",
                        "first_render_s": f"{t['first']:.4f}",
                        "compile_s": f"{t['compile']:.4f}",
                        "ratio_to_lacroute": f"{t['median'] / base:.3f}" if base else "",
                        "repeats": repeats,
                    })
                    print(rows[-1], flush=True)
    return rows


def plot(rows, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    workloads = sorted({r["workload"] for r in rows}, key=list(WORKLOADS).index)
    fig, axes = plt.subplots(1, len(workloads), figsize=(4.2 * len(workloads), 3.4),
                             constrained_layout=True, squeeze=False)
    for ax, w in zip(axes[0], workloads, strict=True):
        for m in MODES:
            sub = [r for r in rows if r["workload"] == w and r["mode"] == m]
            if sub:
                ax.plot([r["oversampling"] for r in sub],
                        [float(r["median_s"]) * 1e3 for r in sub], "o-", label=m)
        ax.set_title(w)
        ax.set_xlabel("oversampling N")
        ax.set_ylabel("median render time [ms]")
        ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--workloads", default="ml256,ml512,engine512")
    parser.add_argument("--oversamplings", default=",".join(map(str, OVERSAMPLINGS)))
    parser.add_argument("--quick", action="store_true", help="ml256 only, N in 1, 5, 3 repeats")
    args = parser.parse_args()
    import mi_opacorr
    from mi_opacorr.experiment import FIGURES, write_csv, write_sidecar

    mi_opacorr.set_variant("llvm_ad_rgb")
    workloads = ["ml256"] if args.quick else args.workloads.split(",")
    oversamplings = (1, 5) if args.quick else tuple(int(x) for x in args.oversamplings.split(","))
    repeats = 3 if args.quick else args.repeats
    start = time.perf_counter()
    rows = run(workloads, oversamplings, repeats)
    suffix = "_quick" if args.quick else ""
    write_csv(FIGURES / f"{NAME}{suffix}.csv", rows)
    plot(rows, FIGURES / f"{NAME}{suffix}.png")
    write_sidecar(FIGURES / f"{NAME}{suffix}.json", time.perf_counter() - start,
                  repeats=repeats, timing="wall time of mi.render + dr.eval, warm, "
                  "round-robin over modes; compile measured on the first render")


if __name__ == "__main__":
    main()
