"""Does the planner's calibration rank the read strategies as the full frames do, view by view?

The planner (mi_opacorr.planner) times each applicable read strategy's march over a few
thousand calibration rays a view (mi_opacorr.calibration: interleaved rounds, each
strategy's fastest round a view) and keeps the fastest over the three views summed. This
times, for the scenes of ``bench_planner.py`` (real CTs through ``load_volume`` and 8-bit
noise, 512^2, lacroute, the thin ramp, termination off), every strategy forced
(``--window``: the CT's window preset instead of the thin ramp), both ways and view by view:
full frames (warm medians of ``--repeats``, interleaved) and the planner's calibration over
that view's calibration rays (its rounds and ``time_march``: the fastest of its runs, from
cold caches where the planner flushes them). A row per view says whether the two rank the
strategies alike (``agree``) and how much slower the first calibration's pick of the view
runs in frames (``calibration_pick_over_best``); the summary row per configuration does the
same for the planner's pick over the three views, and says in how many of ``--rounds``
calibrations (each one the planner's, interleaved) the pick was the fastest, with the caches
as the planner has them, every strategy warm, and every one from flushed caches
(``{state}_rounds_fastest``, the worst pick's frame time over the fastest's:
``{state}_worst_over_best``), and what the calibrations pooled pick (each strategy's
fastest calibration a view: ``{state}_pooled_over_best``, 1 where that is the fastest).

Outputs: figures/bench_calibration_views{suffix}.{csv,json} (a row per view) and
figures/bench_calibration_views{suffix}_summary.csv (a row per configuration).

Usage: python scripts/bench_calibration_views.py [--volumes foot,engine,lobster,random256]
       [--transfers gray,shaded] [--oversamplings 1,2,5] [--repeats 3] [--rounds 3] [--window]
       [--suffix _zen3]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import drjit as dr
import mitsuba as mi
from bench_planner import (
    RESOLUTION,
    VIEWS,
    configurations,
    even_rows,
    frame_medians,
    strategies_for,
)
from bench_user_path import opacity_scale

from mi_opacorr import axis_views, calibration, cpu, harness, planner, plans, read_strategies
from mi_opacorr.outputs import write_csv
from mi_opacorr.volume_scenes import key_light, sensor

NAME = "bench_calibration_views"


def scene_for(volume, transfer: str, n: int, strategy: str, window: bool):
    """bench_planner's scene (the thin ramp, termination off) or, ``window``, the CT's
    ``window`` preset with early termination (bench_user_path --window)."""
    tf = ({"transfer_function": "window"} if window else
          {"termination_threshold": 1.0,
           "max_value": 255.0 / opacity_scale(max(volume.data.shape))})
    scene = {"type": "scene", "integrator": {
        "type": "opacorr", "volume": volume.plugin_dict(), "correction": "lacroute",
        "oversampling": n, "read_strategy": strategy, "transfer": transfer, **tf},
        "light": key_light(volume, VIEWS[-1])}
    for i, view in enumerate(VIEWS):
        scene[f"view{i}"] = sensor(volume, view, (RESOLUTION, RESOLUTION))
    return mi.load_dict(scene)


#: How the caches stand before each timed calibration run: as the planner has them (flushed
#: only where a strategy's data and tables exceed calibration.COLD_WORKING_SET_LLCS
#: last-level caches), every strategy warm, or every one from flushed caches.
CACHE_STATES = ("planner", "warm", "flushed")


def calibration_times(scene, state: str = "planner") -> list[float]:
    """The calibration march's time (ms) along each calibration view, the planner's way,
    with the scene's forced strategy and the caches as ``state`` (CACHE_STATES) says."""
    integrator = scene.integrator()
    grid, need = integrator.grid, integrator._need
    jitter = mi.Float(0.5) if integrator.jitter else None

    def march(ray):
        with dr.suspend_grad():
            return integrator._march(plans.render_plan(integrator, ray), scene, None, ray,
                                     mi.Bool(True), offset=jitter)

    views = calibration.calibration_views(axis_views.applies(integrator))
    rays = [calibration.calibration_rays(grid.to_grid, grid.resolution, d) for d in views]
    working_set = planner.data_bytes(grid) + integrator._reads.strategy.table_bytes(grid, need)
    cold = {"planner": working_set > (calibration.COLD_WORKING_SET_LLCS
                                      * cpu.cpu_facts()["last_level_cache"]),
            "warm": False, "flushed": True}[state]
    flush = calibration.CacheFlush() if cold else None
    with calibration.blocks_for(dr.width(rays[0].o)):
        return calibration.time_march(march, rays, flush)[1]


def planner_calibration(scenes: dict, state: str) -> dict[str, list[float]]:
    """One calibration as the planner's (calibration.CALIBRATION_ROUNDS interleaved rounds,
    every other one reversed, each strategy's fastest round a view): strategy -> ms a view,
    the caches as ``state`` says (each scene keeps its forced strategy's tables)."""
    fastest, order = {}, list(scenes)
    for _ in range(calibration.CALIBRATION_ROUNDS):
        for s in order:
            ms = calibration_times(scenes[s], state)
            fastest[s] = [min(a, b) for a, b in zip(fastest.get(s, ms), ms, strict=True)]
        order.reverse()
    return fastest


def measure(volume, transfer: str, n: int, repeats: int, rounds: int, window: bool
            ) -> tuple[dict, list, dict]:
    """``(frame medians, calibration rounds, table bytes)``: each strategy -> a list in
    VIEWS order; a round: cache state -> strategy -> a list in VIEWS order."""
    def make_scene(volume, transfer, n, strategy):
        return scene_for(volume, transfer, n, strategy, window)

    scenes = {s: make_scene(volume, transfer, n, s)
              for s in strategies_for(make_scene, volume, transfer, n)}
    integrator = next(iter(scenes.values())).integrator()
    sizes = {s: read_strategies.BY_NAME[s].table_bytes(integrator.grid, integrator._need)
             for s in scenes}
    frames = frame_medians(scenes, repeats)
    calibrations = [{state: planner_calibration(scenes, state) for state in CACHE_STATES}
                    for _ in range(rounds)]
    return frames, calibrations, sizes


def view_row(config: dict, i: int, frames: dict, calibration_ms: dict, sizes: dict) -> dict:
    """One view: the frames' and the (first round's, planner's caches) calibration's times,
    whether they rank the strategies alike, the calibration's pick over the fastest."""
    frame_ms = {s: v[i] for s, v in frames.items()}
    view_ms = {s: v[i] for s, v in calibration_ms.items()}
    best = min(frame_ms, key=frame_ms.get)
    pick = planner.choose(view_ms, sizes)
    return {**config, "view": VIEWS[i],
            **{f"{s}_ms": f"{frame_ms[s]:.1f}" for s in frames},
            **{f"{s}_calibration_ms": f"{view_ms[s]:.2f}" for s in frames},
            "best": best, "calibration_pick": pick,
            "agree": sorted(frame_ms, key=frame_ms.get) == sorted(view_ms, key=view_ms.get),
            "calibration_pick_over_best": f"{frame_ms[pick] / frame_ms[best]:.3f}",
            "cpu": cpu.describe()}


def rows_of(name: str, volume, transfer: str, n: int, repeats: int, rounds: int,
            window: bool) -> tuple[list, dict]:
    """(a row per view, the configuration's summary row: per cache state, in how many
    rounds the pick over the three views was the fastest and its worst over the fastest)."""
    frames, calibrations, sizes = measure(volume, transfer, n, repeats, rounds, window)
    config = {"volume": name, "dims": "x".join(map(str, volume.data.shape[::-1])),
              "tf": "window" if window else "thin ramp", "transfer": transfer,
              "oversampling": n}
    rows = [view_row(config, i, frames, calibrations[0]["planner"], sizes)
            for i in range(len(VIEWS))]
    totals = {s: sum(v) for s, v in frames.items()}
    best = min(totals, key=totals.get)
    summary = {**config, "best": best}
    for state in CACHE_STATES:
        picks = [planner.choose({s: sum(v) for s, v in r[state].items()}, sizes)
                 for r in calibrations]
        if state == "planner":
            summary.update({"planner_pick": picks[0], "planner_pick_over_best":
                            f"{totals[picks[0]] / totals[best]:.3f}"})
        summary[f"{state}_rounds_fastest"] = sum(p == best for p in picks)
        summary[f"{state}_worst_over_best"] = f"{max(totals[p] for p in picks) / totals[best]:.3f}"
        # the calibrations pooled: each strategy's fastest calibration a view, as a
        # calibration with more rounds would choose
        pooled = planner.choose({s: sum(min(r[state][s][i] for r in calibrations)
                                        for i in range(len(VIEWS))) for s in frames}, sizes)
        summary[f"{state}_pooled_over_best"] = f"{totals[pooled] / totals[best]:.3f}"
    summary.update({"rounds": rounds, "views_agreeing": sum(r["agree"] for r in rows),
                    "cpu": cpu.describe()})
    print(summary, flush=True)
    return rows, summary


def configure(parser) -> None:
    parser.add_argument("--volumes", default="foot,engine,lobster,random256")
    parser.add_argument("--transfers", default="gray,shaded")
    parser.add_argument("--oversamplings", default="1,2,5")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=3,
                        help="planner calibrations of each cache state, interleaved")
    parser.add_argument("--window", action="store_true",
                        help="the window preset, with early termination, for the thin ramp")
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    rows, summaries = [], []
    with tempfile.TemporaryDirectory() as folder:
        for configuration in configurations(args, Path(folder)):
            view_rows, summary = rows_of(*configuration, args.repeats, args.rounds,
                                         args.window)
            rows += view_rows
            summaries.append(summary)
    write_csv(run.path(args.suffix + "_summary", "csv"), summaries)
    run.finish(even_rows(rows), suffix=args.suffix, views=list(VIEWS),
               calibration_tiles=calibration.CALIBRATION_TILES)


if __name__ == "__main__":
    main()
