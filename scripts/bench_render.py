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

import matplotlib

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.scenes import ensure_marschner_lobb, scene_path

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_render"
MODES = CORRECTIONS
WORKLOADS = {
    "ml256": ("marschner_lobb", 256),
    "ml512": ("marschner_lobb", 512),
    "engine512": ("engine", 512),
    "foot512": ("foot", 512),
}
OVERSAMPLINGS = (1, 2, 3, 5, 8, 10, 16)


def run(workloads, oversamplings, repeats, modes=MODES) -> list[dict]:
    """Per workload and N, one interleaved sweep over the modes."""
    ensure_marschner_lobb()
    rows = []
    for workload in workloads:
        scene_name, resolution = WORKLOADS[workload]
        for n in oversamplings:
            cells = harness.sweep_rows(scene_path(scene_name), {"correction": list(modes)},
                                       fixed={"resolution": resolution, "oversampling": n},
                                       repeats=repeats)
            base = next((float(c["time_s"]) for c in cells if c["correction"] == "lacroute"),
                        None)
            for c in cells:
                rows.append({
                    "workload": workload, "oversampling": n, "mode": c["correction"],
                    "median_s": c["time_s"], "min_s": c["time_min_s"], "max_s": c["time_max_s"],
                    "kernel_median_s": c["kernel_s"], "compile_s": c["compile_s"],
                    "ratio_to_lacroute": f"{float(c['time_s']) / base:.3f}" if base else "",
                    "repeats": repeats,
                })
                print(rows[-1], flush=True)
    return rows


def plot(rows, path) -> None:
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


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--workloads", default="ml256,ml512,engine512")
    parser.add_argument("--oversamplings", default=",".join(map(str, OVERSAMPLINGS)))
    parser.add_argument("--quick", action="store_true", help="ml256 only, N in 1, 5, 3 repeats")


def main() -> None:
    run_ = harness.start(NAME, __doc__, configure)
    args = run_.args
    workloads = ["ml256"] if args.quick else args.workloads.split(",")
    oversamplings = (1, 5) if args.quick else tuple(int(x) for x in args.oversamplings.split(","))
    repeats = 3 if args.quick else args.repeats
    rows = run(workloads, oversamplings, repeats)
    run_.finish(rows, plot=lambda path: plot(rows, path), suffix="_quick" if args.quick else "",
                repeats=repeats, timing="mi_opacorr.timing: wall time of mi.render + dr.eval, "
                "warm, round-robin over modes (one sweep per workload and N); compile "
                "measured on the first render")


if __name__ == "__main__":
    main()
