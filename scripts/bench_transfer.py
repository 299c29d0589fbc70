"""Transfer-function evaluation: direct piecewise-linear code against a 1D table, measured.

(1) Kernel cost: 2^22 random data values classified by the direct code the integrator traces
(one clipped ramp per segment, ``classification.piecewise_linear``) with k control points,
against a float32 1D table of R entries (one gather of 2 neighbours + lerp), opacity alone and
opacity + RGB; warm, interleaved, median of ``--repeats``. (2) The table's error against the
exact function for a sharp TF (an opacity peak 2 % of the range wide) at R = 256, 1024, 4096.
(3) Whole renders (engine, 256^2, lacroute N = 2, termination off) with TFs of k points, as the
integrator evaluates them (direct up to TF_DIRECT_MAX_POINTS = 16 points, a table beyond),
against Eq 7.

Outputs: figures/bench_transfer.{csv,json}.

Usage: python scripts/bench_transfer.py [--repeats 7]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.classification import piecewise_linear
from mi_opacorr.scenes import ensure_generated
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_transfer"
VALUES = 1 << 22
POINTS = (2, 4, 8, 16, 32, 64)
TABLE_SIZE = 1024
ERROR_TABLE_SIZES = (256, 1024, 4096)
#: The sharp TF of the error measurement: opacity 0 -> 0.9 -> 0 over 2 % of [0, 255].
PEAK = ((0.0, 0.0), (125.0, 0.0), (127.5, 0.9), (130.0, 0.0), (255.0, 0.0))
RENDER_POINTS = (4, 16, 17, 64, 200)


def random_tf(k: int, rng) -> tuple[tuple, list, list]:
    xs = tuple(np.sort(rng.choice(np.arange(1, 255), k, replace=False)).astype(float))
    return xs, [float(y) for y in rng.random(k)], [tuple(map(float, rng.random(3)))
                                                   for _ in range(k)]


def table_lookup(table, s, size: int):
    x = dr.clip(s * ((size - 1) / 255.0), 0.0, size - 1.0)
    i = dr.minimum(mi.UInt32(x), size - 2)
    f = x - mi.Float(i)
    return dr.lerp(dr.gather(mi.Float, table, i), dr.gather(mi.Float, table, i + 1), f)


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        dr.eval(fn())
        dr.sync_thread()
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])  # the first call compiles


def cases(xs: tuple, ys: list, colours: list, s) -> dict:
    """The four evaluations of one TF: direct and tabled, opacity alone and with RGB."""
    grid = np.linspace(0, 255, TABLE_SIZE)
    table = mi.Float(np.interp(grid, xs, ys).astype(np.float32))
    rgb = [mi.Float(np.interp(grid, xs, [c[ch] for c in colours]).astype(np.float32))
           for ch in range(3)]
    colour_values = [mi.Color3f(*c) for c in colours]
    return {
        "direct_opacity": lambda: piecewise_linear(xs, ys, s),
        "table_opacity": lambda: table_lookup(table, s, TABLE_SIZE),
        "direct_rgba": lambda: (piecewise_linear(xs, ys, s),
                                piecewise_linear(xs, colour_values, s)),
        "table_rgba": lambda: (table_lookup(table, s, TABLE_SIZE),
                               *(table_lookup(t, s, TABLE_SIZE) for t in rgb)),
    }


def kernel_rows(repeats: int, rng) -> list[dict]:
    s = mi.Float(rng.random(VALUES).astype(np.float32) * 255.0)
    dr.eval(s)
    rows = []
    for k in POINTS:
        xs, ys, colours = random_tf(k, rng)
        times = {name: timed(fn, repeats) for name, fn in cases(xs, ys, colours, s).items()}
        for name, t in times.items():
            rows.append({"part": "kernel", "case": name, "points": k, "table_size": TABLE_SIZE
                         if name.startswith("table") else "", "median_ms": f"{1e3 * t:.3f}",
                         "ns_per_value": f"{1e9 * t / VALUES:.3f}",
                         "over_direct": f"{t / times[name.replace('table', 'direct')]:.2f}"})
            print(rows[-1], flush=True)
    return rows


def error_rows() -> list[dict]:
    xs, ys = np.array(PEAK).T
    fine = np.linspace(0.0, 255.0, 2_000_001)
    exact = np.interp(fine, xs, ys)
    rows = []
    for size in ERROR_TABLE_SIZES:
        grid = np.linspace(0.0, 255.0, size)
        tabled = np.interp(fine, grid, np.interp(grid, xs, ys).astype(np.float32))
        rows.append({"part": "table_error", "case": "peak 2% wide", "table_size": size,
                     "max_abs_error": f"{np.abs(tabled - exact).max():.4g}",
                     "mean_abs_error": f"{np.abs(tabled - exact).mean():.4g}"})
        print(rows[-1])
    return rows


def render_rows(repeats: int, rng) -> list[dict]:
    """The engine (its .vol, placed by its box) at 256^2, lacroute N = 2: Eq 7 and TFs of k
    random points (opacity <= 0.2 per unit step), timed side by side."""
    volume = load_volume(ensure_generated("engine"))
    options = {"correction": "lacroute", "oversampling": 2, "max_value": 255.0,
               "termination_threshold": 1.0}  # every ray marches the whole box
    scenes = {"eq7": mi.load_dict(volume_scene(volume, "-z", (256, 256), **options))}
    for k in RENDER_POINTS:
        xs, ys, _ = random_tf(k, rng)
        points = " ".join(f"{x:g} {0.2 * y:.4f}" for x, y in zip(xs, ys, strict=True))
        scenes[f"tf{k}"] = mi.load_dict(volume_scene(volume, "-z", (256, 256),
                                                     opacity_points=points, **options))
    timings = time_interleaved(scenes, repeats)
    base = timings["eq7"]["median"]
    rows = [{"part": "render", "case": key, "points": key[2:] if key != "eq7" else 0,
             "median_ms": f"{1e3 * t['median']:.2f}", "over_eq7": f"{t['median'] / base:.3f}"}
            for key, t in timings.items()]
    for r in rows:
        print(r)
    return rows


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--repeats", type=int,
                                                                default=7))
    rng = np.random.default_rng(17)
    rows = kernel_rows(run.args.repeats, rng) + error_rows() + render_rows(run.args.repeats, rng)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    run.finish([{k: r.get(k, "") for k in keys} for r in rows], values=VALUES,
               peak=PEAK, table_size=TABLE_SIZE)


if __name__ == "__main__":
    main()
