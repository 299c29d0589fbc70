"""How far apart the views must stay: the march's memory reads alone, per view, against the
whole render.

The goal: every view within 1.3x of the fastest. The packed gray march at N = 1 reads
two face words (4 bytes each: a cell's 8 corner values) a sample, along x one (the face
shift: consecutive cells share a face); the rest is arithmetic on values in registers. This
script marches the very rays of the render
(Mitsuba's camera rays in the tiled order, the same unit steps and samples) with a loop that
only computes each sample's corner-table addresses, reads the words and adds their low bytes
(``reads``), beside the full render
(``render``, ``mi.render`` of the same scene), for the six axis views and 30,20, random
8-bit data at ``--size`` (default 512^3: the face words are 512 MiB, out of every cache), one
sample a unit step, 512^2, termination off. A render can be no faster than its own reads
(they overlap the arithmetic at best), so ``reads`` of the slowest view over ``render`` of
the fastest is a floor on the spread of the views with this storage layout, whatever the
arithmetic. Warm medians of ``--repeats`` interleaved runs.

Outputs: figures/bench_view_bound.{csv,json,png}.

At 1024^3 (``--size 1024 --suffix _1024``) no lookup table fits the default lookup_memory
(the memory targets): the render, and these reads, take the packed values (8 a sample;
along x the face shift's 4, from words a lane reads once per 4 cells).

Usage: python scripts/bench_view_bound.py [--size 512] [--repeats 5] [--suffix _1024]
"""

from __future__ import annotations

import functools
import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import corner_cache, harness, march, plans, wavefront
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import sensor
from mi_opacorr.volumes import write_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_view_bound"
RESOLUTION = 512
VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z", "30,20")
OPACITY_SCALE = 4.0  # the thin ramp of bench_user_path: s = 4 / size


@dr.syntax
def read_cells(integrator, ray: mi.Ray3f) -> mi.Float:
    """The render's samples of each ray, reduced to their corner-table reads: the face words
    of each sample's cell, or along x the one the face shift reads (the render's own plan
    for these rays: its axis specialization and corner reuse)."""
    plan, grid = plans.render_plan(integrator, ray), integrator.grid
    words = grid.data()
    o, d = grid.ray_to_grid(ray)
    t_enter, t_exit = grid.box_interval(o, d)
    t_enter = dr.maximum(t_enter, 0.0)
    n = mi.UInt32(dr.select(t_exit > t_enter,
                            dr.floor((t_exit - t_enter) / plan.unit_step + 0.5), 0.0))
    seg = march.Segment(o, d, t_enter, n, plan.sample_offset)
    k, total = mi.UInt32(0), mi.Float(0.0)
    cache = corner_cache.empty(plan.reuse)
    while k < n:
        g = march.point(plan, seg, t_enter + (mi.Float(k) + plan.sample_offset) * plan.unit_step)
        _, _, lower = grid.cell_corner(g)
        terms = grid.lower_terms(words, lower)
        if dr.hint(plan.reuse in (corner_cache.FACES, corner_cache.WORD_FACES), mode="scalar"):
            faces, cache = corner_cache.shifted_faces(
                cache, lower[0], functools.partial(face_read, grid, words, terms))
        else:
            faces = [face_read(grid, words, terms, ex)[0] for ex in (0, 1)]
        for face in faces:
            total += face
        k += 1
    return total


def face_read(grid, words, terms, ex: int, rows=None) -> tuple[mi.Float, object]:
    """What a lookup reads of the cell's lower (``ex`` 0) or upper x face, reduced to one
    float (what the face shift caches), and the rows' words a lane holds (the face shift
    over packed words): a face word's first value, or without the face words (1024^3: none
    fits the memory targets) the sum of the face's 4 packed values."""
    if grid.corners is not None:
        return mi.Float(grid.corners.read(terms, ex) & 0xFF), rows
    values, rows = grid._face_values(words, terms, ex, rows)
    return sum(values), rows


def reads_only(scene, index: int):
    """A frame of :func:`read_cells` over the sensor's rays in the tiled order."""
    integrator = scene.integrator()
    sensor_ = scene.sensors()[index]
    lanes = wavefront.lanes_in_tiles(*wavefront.film_pixels(sensor_.film()), 1)

    def frame():
        _, _, ray, _, _ = wavefront.camera_rays(scene, sensor_, 0, 1, integrator.aov_names())
        ray = mi.Ray3f(ray.o, ray.d, ray.maxt, ray.time, ray.wavelengths)
        (ray,) = wavefront.permute(lanes, ray)
        return read_cells(integrator, ray)
    return frame


def timed(run, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        dr.eval(run())
        dr.sync_thread()
        times.append(time.perf_counter() - start)
    return times


def measure(scene, repeats: int) -> list[dict]:
    rows = []
    for i, view in enumerate(VIEWS):
        runs = {"render": lambda i=i: mi.render(scene, sensor=i), "reads": reads_only(scene, i)}
        for run in runs.values():  # compile
            timed(run, 1)
        times = {k: [] for k in runs}
        for _ in range(repeats):
            for k, run in runs.items():
                times[k] += timed(run, 1)
        row = {"view": view, **{f"{k}_ms": f"{1e3 * statistics.median(v):.1f}"
                                for k, v in times.items()}}
        row["reads_share"] = f"{float(row['reads_ms']) / float(row['render_ms']):.2f}"
        rows.append(row)
        print(row, flush=True)
    return rows


def summary(rows: list[dict]) -> dict:
    render = {r["view"]: float(r["render_ms"]) for r in rows}
    reads = {r["view"]: float(r["reads_ms"]) for r in rows}
    fastest = min(render, key=render.get)
    slowest_reads = max(reads, key=reads.get)
    return {"fastest_render_view": fastest, "slowest_reads_view": slowest_reads,
            "render_spread": round(max(render.values()) / min(render.values()), 2),
            "reads_spread": round(max(reads.values()) / min(reads.values()), 2),
            "spread_floor": round(reads[slowest_reads] / render[fastest], 2)}


def plot(rows: list[dict], path) -> None:
    fig, ax = plt.subplots(figsize=(7, 3.4), constrained_layout=True)
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [float(r["render_ms"]) for r in rows], 0.4, label="render")
    ax.bar(x + 0.2, [float(r["reads_ms"]) for r in rows], 0.4, label="corner-table reads alone")
    ax.set_xticks(x, [r["view"] for r in rows])
    ax.set_ylabel("median frame (ms)")
    ax.set_title("Per view: the whole render and its memory reads alone", fontsize=9)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: (
        p.add_argument("--size", type=int, default=512),
        p.add_argument("--repeats", type=int, default=5),
        p.add_argument("--suffix", default="", help="write bench_view_bound<suffix>.*")))
    size = run.args.size
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "random.vol"
        data = np.random.default_rng(size).integers(0, 256, (size,) * 3, dtype=np.uint8)
        write_vol(path, data, uint8=True)
        del data
        volume = load_volume(path)
        scene = mi.load_dict({"type": "scene", "integrator": {
            "type": "opacorr", "volume": volume.plugin_dict(), "correction": "lacroute",
            "termination_threshold": 1.0, "max_value": 255.0 * size / OPACITY_SCALE},
            **{f"view{i}": sensor(volume, v, (RESOLUTION, RESOLUTION))
               for i, v in enumerate(VIEWS)}})
    table = "face words" if scene.integrator().grid.corners is not None else "packed words"
    rows = measure(scene, run.args.repeats)
    info = summary(rows)
    print(info)
    run.finish(rows, plot=lambda path: plot(rows, path), suffix=run.args.suffix, size=size,
               resolution=RESOLUTION, repeats=run.args.repeats, reads=table, **info)


if __name__ == "__main__":
    main()
