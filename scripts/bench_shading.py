"""Cost of the shaded transfer function against the gray one: warm, interleaved, as ratios.

For each workload (CT scene at 512^2, Marschner–Lobb at 256^2) and N in {1, 5}: the gray
render and the shaded renders with gradient scheme 1 (``grid``: value + precomputed gradient
gathered per corner) and scheme 2 (``sample``: 7 trilinear lookups), each correction in
``--modes``, timed round-robin ``--repeats`` times after one compiling render (compile time
reported apart). Reported: median wall time and the ratio shaded / gray at equal mode and N
(the target: at most 2.5).

Outputs: figures/bench_shading.{csv,json}.

Usage: python scripts/bench_shading.py [--repeats 7] [--workloads engine512,foot512,ml256]
"""

from __future__ import annotations

from mi_opacorr import harness
from mi_opacorr.scenes import ensure_marschner_lobb, scene_path

NAME = "bench_shading"
WORKLOADS = {"ml256": ("marschner_lobb", 256), "engine512": ("engine", 512),
             "foot512": ("foot", 512), "lobster512": ("lobster", 512)}
#: The transfer functions compared, as cells of the sweep (label: parameters).
TRANSFERS = {"gray": {"transfer": "gray"},
             "shaded_grid": {"transfer": "shaded", "gradient": "grid"},
             "shaded_sample": {"transfer": "shaded", "gradient": "sample"}}


def run(workloads, oversamplings, modes, repeats) -> list[dict]:
    """Per workload, N and mode, one interleaved sweep over the transfer functions."""
    ensure_marschner_lobb()
    rows = []
    for workload in workloads:
        scene_name, resolution = WORKLOADS[workload]
        for n in oversamplings:
            for mode in modes:
                cells = harness.sweep_rows(
                    scene_path(scene_name), {}, cells=list(TRANSFERS.values()),
                    fixed={"resolution": resolution, "correction": mode, "oversampling": n},
                    repeats=repeats)
                gray = float(cells[0]["time_s"])
                for key, c in zip(TRANSFERS, cells, strict=True):
                    rows.append({
                        "workload": workload, "oversampling": n, "mode": mode,
                        "transfer": key, "median_s": c["time_s"], "min_s": c["time_min_s"],
                        "max_s": c["time_max_s"], "compile_s": c["compile_s"],
                        "ratio_to_gray": f"{float(c['time_s']) / gray:.3f}", "repeats": repeats,
                    })
                    print(rows[-1], flush=True)
    return rows


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--workloads", default="engine512,foot512,ml256")
    parser.add_argument("--oversamplings", default="1,5")
    parser.add_argument("--modes", default="lacroute,newman")


def main() -> None:
    run_ = harness.start(NAME, __doc__, configure)
    args = run_.args
    rows = run(args.workloads.split(","), [int(x) for x in args.oversamplings.split(",")],
               args.modes.split(","), args.repeats)
    run_.finish(rows, repeats=args.repeats,
                timing="mi_opacorr.timing: wall time of mi.render + dr.eval, warm, round-robin "
                "over transfer functions; compile measured on the first render")


if __name__ == "__main__":
    main()
