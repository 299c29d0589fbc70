"""The README's gallery scene: a CT volume on a table before a mirror, in its light.

``scenes/ct_on_table.xml``: the engine CT (read from the data folder in place by
``opacorr_grid``) standing on a diffuse table before a mirror, an area light, a sun and a
constant sky; ``opacorr`` (newman, N = 2, shaded, a piecewise-linear transfer function)
nests the scene's ``path`` integrator and traces its light paths (``scene_light = paths``:
the engine's shadow on the table, the engine in the mirror). Renders it at ``--spp`` and
times, warm (medians of ``--repeats``, interleaved; the first render's time, compile
included, apart): the traced paths, the composite (``scene_light = composite``: the nested
``path`` behind the volume, no shadow), the nested ``path`` alone on the same scene
(``mi.render(scene, integrator=nested)``).

Outputs: figures/ct_on_table.{png,csv,json} (the PNG is the render, tone mapped by Mitsuba's
sRGB conversion).

Usage: python scripts/ct_on_table.py [--spp 64] [--width 640 --height 480] [--repeats 3]
       [--data-dir DIR]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.datasets import DATASETS, data_dir
from mi_opacorr.scenes import scene_path

NAME = "ct_on_table"
DATASET = "engine"


def timed(render) -> float:
    start = time.perf_counter()
    dr.eval(render())
    dr.sync_thread()
    return time.perf_counter() - start


def configure(parser) -> None:
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--data-dir", default=None,
                        help="data folder (default: MI_OPACORR_DATA or ../shared/data)")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    volume = data_dir(args.data_dir) / DATASETS[DATASET].path
    scenes = {light: mi.load_file(str(scene_path(NAME)), volume=str(volume), spp=args.spp,
                                  resolution=args.width, height=args.height, scene_light=light)
              for light in ("paths", "composite")}
    scene = scenes["paths"]
    nested = scene.integrator().nested
    renders = {"paths": lambda: mi.render(scene),
               "composite": lambda: mi.render(scenes["composite"]),
               "nested_alone": lambda: mi.render(scene, integrator=nested)}
    first = {key: timed(render) for key, render in renders.items()}
    times = {key: [] for key in renders}
    for _ in range(args.repeats):  # interleaved
        for key, render in renders.items():
            times[key].append(timed(render))
    median = {key: statistics.median(v) for key, v in times.items()}
    median["paths_over_composite"] = median["paths"] / median["composite"]
    rows = [{"part": key, "median_s": f"{value:.3f}",
             "first_s": f"{first[key]:.3f}" if key in first else ""}
            for key, value in median.items()]
    image = np.array(mi.render(scene))
    run.out.mkdir(parents=True, exist_ok=True)
    mi.util.write_bitmap(str(run.path("", "png")), image[..., :3])
    print(rows)
    run.finish(rows, dataset=DATASET, spp=args.spp, width=args.width, height=args.height,
               repeats=args.repeats, scene=f"scenes/{NAME}.xml")


if __name__ == "__main__":
    main()
