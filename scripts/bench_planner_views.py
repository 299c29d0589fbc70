"""Would a read strategy chosen per view beat the planner's one choice per volume?

The planner picks one read strategy per CPU, data type, size class, transfer and N, for every
view (docs/benchmarks.md: "Reading the grid on your CPU"). This times every applicable
strategy forced, per view (the scenes of ``bench_planner.py``: real CTs through
``load_volume`` and 8-bit noise, 512^2, lacroute, the thin ramp, termination off; warm
medians of ``--repeats``, interleaved), and compares the best single strategy for the three
views together with the best strategy of each view: ``per_view_gain`` is the one choice's
summed frame time over the per-view choices' (1: a choice per view gains nothing).

Outputs: figures/bench_planner_views{suffix}.{csv,json} (a row per view) and
figures/bench_planner_views{suffix}_summary.csv (a row per configuration).

Usage: python scripts/bench_planner_views.py [--volumes foot,engine,lobster,random256]
       [--transfers gray,shaded] [--oversamplings 1,2,5] [--repeats 3] [--suffix _zen5]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from bench_planner import VIEWS, configurations, even_rows, frame_medians, scene_for, strategies_for

from mi_opacorr import cpu, harness
from mi_opacorr.outputs import write_csv

NAME = "bench_planner_views"


def view_times(volume, transfer: str, n: int, repeats: int) -> dict[str, list[float]]:
    """Each applicable strategy's median frame time (ms) per view, in VIEWS order."""
    scenes = {s: scene_for(volume, transfer, n, s)
              for s in strategies_for(scene_for, volume, transfer, n)}
    return frame_medians(scenes, repeats)


def rows_of(name: str, volume, transfer: str, n: int, repeats: int) -> tuple[list, dict]:
    """(a row per view, the configuration's summary row)."""
    medians = view_times(volume, transfer, n, repeats)
    config = {"volume": name, "dims": "x".join(map(str, volume.data.shape[::-1])),
              "transfer": transfer, "oversampling": n}
    rows = []
    for i, view in enumerate(VIEWS):
        best = min(medians, key=lambda s: medians[s][i])
        rows.append({**config, "view": view,
                     **{f"{s}_ms": f"{medians[s][i]:.1f}" for s in medians},
                     "best": best, "cpu": cpu.describe()})
    totals = {s: sum(v) for s, v in medians.items()}
    one = min(totals, key=totals.get)
    per_view = sum(min(v[i] for v in medians.values()) for i in range(len(VIEWS)))
    summary = {**config, "one_choice": one, "one_choice_ms": f"{totals[one]:.1f}",
               "per_view_ms": f"{per_view:.1f}",
               "per_view_gain": f"{totals[one] / per_view:.3f}",
               "views_disagree": len({r["best"] for r in rows}) > 1, "cpu": cpu.describe()}
    print(summary, flush=True)
    return rows, summary


def configure(parser) -> None:
    parser.add_argument("--volumes", default="foot,engine,lobster,random256")
    parser.add_argument("--transfers", default="gray,shaded")
    parser.add_argument("--oversamplings", default="1,2,5")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    rows, summaries = [], []
    with tempfile.TemporaryDirectory() as folder:
        for configuration in configurations(args, Path(folder)):
            view_rows, summary = rows_of(*configuration, args.repeats)
            rows += view_rows
            summaries.append(summary)
    write_csv(run.path(args.suffix + "_summary", "csv"), summaries)
    run.finish(even_rows(rows), suffix=args.suffix, views=list(VIEWS))


if __name__ == "__main__":
    main()
