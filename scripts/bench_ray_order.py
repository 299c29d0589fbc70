"""Does the order of the rays matter at real size? The integrator's ``sample`` on one
wavefront of camera rays in row order (what Mitsuba's primal render hands it) against the
same rays in 16x16-pixel tiles.

A random 8-bit ``--size``^3 grid (packed ``opacorr_grid``), lacroute N = 1, 512^2, thin
opacity, termination off; views +x, +z and 30,20; warm medians of ``--repeats``, both orders
interleaved in one process, ray generation included; the images must agree (the same rays,
permuted). Not what ``mi.render`` does today: it measures what tracing in tiles would buy.

Outputs: figures/bench_ray_order.{csv,json}.

Usage: python scripts/bench_ray_order.py [--size 1024] [--repeats 3]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import sensor
from mi_opacorr.volumes import write_vol

NAME = "bench_ray_order"
RESOLUTION = 512
TILE = 16
VIEWS = ("+x", "+z", "30,20")
ORDERS = ("rows", "tiles")


def pixel_order(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (x, y) of each lane: row by row, or TILE x TILE tiles taken row by row."""
    lane = np.arange(RESOLUTION * RESOLUTION)
    if kind == "rows":
        return lane % RESOLUTION, lane // RESOLUTION
    tile, inner = lane // TILE**2, lane % TILE**2
    tiles_per_row = RESOLUTION // TILE
    return ((tile % tiles_per_row) * TILE + inner % TILE,
            (tile // tiles_per_row) * TILE + inner // TILE)


def trace(scene, sensor_index: int, kind: str) -> np.ndarray:
    """The intensity of every pixel, traced in ``kind`` order, returned in row order."""
    x, y = pixel_order(kind)
    position = mi.Point2f(mi.Float((x + 0.5) / RESOLUTION), mi.Float((y + 0.5) / RESOLUTION))
    ray, _ = scene.sensors()[sensor_index].sample_ray(0.0, 0.5, position, mi.Point2f(0.5))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, RESOLUTION * RESOLUTION)
    radiance, _, _ = scene.integrator().sample(scene, sampler, ray, None, True)
    dr.eval(radiance)
    dr.sync_thread()
    image = np.zeros(RESOLUTION * RESOLUTION)
    image[y * RESOLUTION + x] = np.asarray(radiance[0])
    return image


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: (p.add_argument("--size", type=int,
                                                                 default=1024),
                                                  p.add_argument("--repeats", type=int,
                                                                 default=3)))
    size = run.args.size
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "random.vol"
        data = np.random.default_rng(size).integers(0, 256, (size,) * 3, dtype=np.uint8)
        write_vol(path, data, uint8=True)
        del data
        volume = load_volume(path, mapped=True)
        scene = mi.load_dict({"type": "scene", "integrator": {
            "type": "opacorr", "volume": volume.plugin_dict(), "correction": "lacroute",
            "termination_threshold": 1.0, "max_value": 255.0 / 0.02},
            **{f"view{i}": sensor(volume, v, (RESOLUTION, RESOLUTION))
               for i, v in enumerate(VIEWS)}})
    rows = []
    for i, view in enumerate(VIEWS):
        times, images = {k: [] for k in ORDERS}, {}
        for _ in range(run.args.repeats + 1):  # the first round compiles
            for kind in ORDERS:
                start = time.perf_counter()
                images[kind] = trace(scene, i, kind)
                times[kind].append(time.perf_counter() - start)
        rows += [{"size": size, "view": view, "order": kind,
                  "median_ms": f"{1e3 * statistics.median(times[kind][1:]):.1f}",
                  "max_abs_difference": f"{np.abs(images[kind] - images['rows']).max():.1e}"}
                 for kind in ORDERS]
        print(rows[-2], rows[-1], flush=True)
    run.finish(rows, resolution=RESOLUTION, tile=TILE, repeats=run.args.repeats)


if __name__ == "__main__":
    main()
