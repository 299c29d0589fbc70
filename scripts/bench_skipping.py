"""Empty-space skipping: speed-up and image difference on CT data, on and off side by side.

The engine, the foot and the full lobster (their generated float32 volumes, placed with the
datasets' spacings), viewed along -z, +x and 30,20 at 512^2, with Eq 7 (``M`` = the data
maximum) and with the ``window`` preset (air transparent below Otsu's threshold), lacroute at
N = 1, 2 and 5 and newman at N = 5: warm renders timed round-robin (``--repeats``) with
``empty_space_skipping`` false (``plain``), with the ray clip to the visible cells alone
(``clip``: what the integrator marches where it chooses not to skip) and with the clip and the
steps over empty cells (``skipping``); the fraction of empty macro cells, the speed-ups
(``speedup``: plain over skipping; ``skip_over_clip``: clip over skipping) and the largest pixel
difference (0 means bit for bit). The skips are forced on wherever a cell is empty (and off
for ``clip``), so that every fraction is measured; ``auto`` says what the integrator takes by
itself for the view after its first render on this machine
(:func:`mi_opacorr.plans.skipping_pays`: off below 5 % empty cells, on from 50 %, measured
by the planner between, for the axis views and the oblique ones apart, with a plan cache of
the run's own), and ``auto_over_best`` the median time of that choice (skipping, or the
clip alone) over the faster of the two, ``calibration_skip_over_march`` the planner's
calibration time with the skips over that without for the view's class (where it measured);
``rule`` and ``rule_over_best`` the same for the built-in rule alone
(:func:`mi_opacorr.plans.min_empty_fraction`). The margins summary replays the planner's
choice from the recorded calibration ratios for other skipping margins
(:data:`mi_opacorr.planner.SKIP_MARGIN`: skip where the calibration ran faster by more): per
margin, the configurations where the choice would be the faster march, and the worst.

Outputs: figures/bench_skipping.{csv,json}, figures/bench_skipping_margins.csv.

Usage: python scripts/bench_skipping.py [--repeats 5] [--resolution 512]
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from mi_opacorr import datasets, harness, planner, plans
from mi_opacorr.outputs import write_csv
from mi_opacorr.scenes import ensure_generated
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import parse_view, volume_scene

NAME = "bench_skipping"
DATASETS = ("engine", "foot", "lobster")
VIEWS = ("-z", "+x", "30,20")
TRANSFER_FUNCTIONS = {"eq7": {}, "window": {"transfer_function": "window"}}
CONFIGS = (("lacroute", 1), ("lacroute", 2), ("lacroute", 5), ("newman", 5))


def load(volume, resolution: int, view: str, mode: str, n: int, tf: dict, **extra) -> mi.Scene:
    return mi.load_dict(volume_scene(volume, view, (resolution, resolution), correction=mode,
                                     oversampling=n, **tf, **extra))


def automatic_choice(*config) -> tuple[bool, str]:
    """Whether the integrator skips by itself in the config's view once its first render
    settled the choice (the view's class in the plan), and the planner's calibration time
    with the skips over that without for the view's class, from the run's plan cache (""
    where the planner did not measure: the rule decided)."""
    scene = load(*config)
    mi.render(scene)
    integrator = scene.integrator()
    view = planner.view_class(parse_view(config[2]))
    plan = integrator._plan
    fraction = plans.empty_share(integrator, integrator.grid.macro_ranges())
    key = planner.skip_key(integrator._reads.key, integrator.correction, fraction)
    measured = (planner.PlanCache().get(key) or {}).get("classes_ms", {}).get(view)
    ratio = f"{measured[planner.SKIP] / measured[planner.MARCH]:.3f}" if measured else ""
    return plan.skip is not None and (plan.skip_in is None or plan.skip_in[view]), ratio


def forced_skipping(integrator, macro) -> dict:
    """:func:`mi_opacorr.plans.skipping_pays` as :func:`force_skips` set it for the scene
    (twins too): on wherever a cell is empty, unless forced off (the clip alone)."""
    return plans.every_view(getattr(integrator, "_bench_skips", True) and macro.fraction > 0.0)


def force_skips(scene: mi.Scene, skips: bool) -> mi.Scene:
    """``scene`` with its skips forced on or off whatever the planner would choose (while
    :func:`forced_skipping` stands in for the rule), its empty space installed again."""
    integrator = scene.integrator()
    integrator._bench_skips = skips
    plans.install_empty_space(integrator, integrator.grid.macro_ranges())
    integrator._axis_views.transfer_changed(integrator)
    return scene


def timed(config, repeats: int) -> tuple[dict, float]:
    """The three marches' timings (plain, clip, skipping) and the share of empty cells."""
    rule = plans.skipping_pays
    plans.skipping_pays = forced_skipping
    try:
        scenes = {"plain": load(*config, empty_space_skipping=False),
                  "clip": force_skips(load(*config), False),
                  "skipping": force_skips(load(*config), True)}
        fraction = scenes["skipping"].integrator()._plan.skip.fraction
        return time_interleaved(scenes, repeats), fraction
    finally:
        plans.skipping_pays = rule


def row(config, labels: dict, repeats: int) -> dict:
    """One configuration's row (``labels``: its dataset, transfer, mode and N)."""
    view, n = config[2], config[4]
    auto, calibration_ratio = automatic_choice(*config)
    t, fraction = timed(config, repeats)
    ms = {key: 1e3 * t[key]["median"] for key in t}
    choice = {True: ms["skipping"], False: ms["clip"]}  # what the integrator marches
    best = min(choice.values())
    rule = fraction >= plans.min_empty_fraction(n)
    difference = max(np.abs(t[key]["image"] - t["plain"]["image"]).max()
                     for key in ("clip", "skipping"))
    return {**labels, "view": view, "empty_cells": f"{fraction:.3f}",
            "auto": "on" if auto else "off", "auto_over_best": f"{choice[auto] / best:.2f}",
            "calibration_skip_over_march": calibration_ratio,
            "rule": "on" if rule else "off", "rule_over_best": f"{choice[rule] / best:.2f}",
            **{f"{key}_ms": f"{ms[key]:.2f}" for key in ms},
            "speedup": f"{ms['plain'] / ms['skipping']:.2f}",
            "skip_over_clip": f"{ms['clip'] / ms['skipping']:.2f}",
            "max_abs_difference": f"{difference:.3g}", "repeats": repeats}


#: The skipping margins the summary replays the choice for (the planner's own among them).
MARGINS = (0.0, 0.05, 0.10, 0.15, 0.20)


def margin_rows(rows: list[dict]) -> list[dict]:
    """Per margin, over the rows the planner measured: how many the choice it would make
    from their calibration ratio marches the faster way (skipping, or the clip alone), and
    the worst ratio of the chosen march's time to the faster one's."""
    measured = [r for r in rows if r["calibration_skip_over_march"]]
    out = []
    for margin in sorted({*MARGINS, planner.SKIP_MARGIN}):
        over = []
        for r in measured:
            skips = float(r["calibration_skip_over_march"]) < 1.0 - margin
            clip, skipping = float(r["clip_ms"]), float(r["skipping_ms"])
            over.append((skipping if skips else clip) / min(clip, skipping))
        out.append({"margin": margin, "planner": margin == planner.SKIP_MARGIN,
                    "configurations": len(over),
                    "fastest": sum(1 for v in over if v <= 1.0),
                    "worst_over_best": f"{max(over, default=1.0):.2f}"})
    return out


def rows_for(name: str, resolution: int, repeats: int) -> list[dict]:
    """One dataset's rows."""
    volume = load_volume(ensure_generated(name), spacing=datasets.DATASETS[name].spacing)
    rows = []
    for tf_name, tf in TRANSFER_FUNCTIONS.items():
        for mode, n in CONFIGS:
            labels = {"dataset": name, "transfer": tf_name, "mode": mode, "oversampling": n}
            for view in VIEWS:
                rows.append(row((volume, resolution, view, mode, n, tf), labels, repeats))
                print(rows[-1], flush=True)
    return rows


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--resolution", type=int, default=512)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows = [r for name in DATASETS  # planned in the run's own cache (harness)
            for r in rows_for(name, run.args.resolution, run.args.repeats)]
    write_csv(run.path("_margins"), margin_rows(rows))
    run.finish(rows, resolution=run.args.resolution, repeats=run.args.repeats,
               timing="mi_opacorr.timing, warm, plain / clip / skipping round-robin")


if __name__ == "__main__":
    main()
