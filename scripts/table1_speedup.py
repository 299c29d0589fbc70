"""Lee & Newman, Table 1 re-measured: speed of the new correction against Lacroute's.

1. Correction alone: the correction kernels applied to one batch of gathered sample
   opacities (2^23 voxels of N samples: 2^20 trilinearly sampled along z from the engine CT
   at random positions, repeated), so interpolation and compositing are factored out. Each
   mode's kernel reads the N opacity arrays and writes the N corrected ones; ``none`` (a
   copy) is the memory-traffic floor, and "net" times subtract it. A net time below the
   spread of the ``none`` kernel's own repeats (3 median absolute deviations) cannot be told
   from zero: it is taken at that spread (``net_resolved`` False; the net ratio is then a
   lower bound). Warm, round-robin, median of repeats.
2. Overall: full render time at N = 5 (256^2, orthographic view along -z, gray transfer
   function, termination 0.99) on every raw dataset of ../shared/data plus Marschner–Lobb,
   as ratios to lacroute; max / mean / min over the datasets, like the paper's table.

The paper reports ~12x for the correction alone and ~1.85x overall (newman faster).

Outputs: figures/table1_speedup.{csv,json} (rows: "correction" and "overall").

Usage: python scripts/table1_speedup.py [--repeats 7] [--data-dir DIR]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import datasets, harness
from mi_opacorr.corrections import CORRECTION_FUNCTIONS, CORRECTIONS
from mi_opacorr.datasets import world_extent
from mi_opacorr.scenes import generated_dir, orthographic_sensor
from mi_opacorr.timing import time_interleaved
from mi_opacorr.twin import Grid
from mi_opacorr.volumes import marschner_lobb_grid, write_vol

NAME = "table1_speedup"
MODES = CORRECTIONS

#: Whole renders also time the field's baselines: pre-integration and Lacroute
#: with jittered ray starts (one sampler draw per ray on top of lacroute), both at N = 5.
OVERALL_CONFIGS = {m: {"correction": m} for m in MODES} | {
    "preintegrated": {"correction": "preintegrated"},
    "lacroute_jitter": {"correction": "lacroute", "jitter": True},
}
CORRECTION_OVERSAMPLINGS = (2, 3, 5, 8, 10, 16)
OVERALL_N = 5
#: Sampled positions, and the voxels a batch holds (the positions repeated): kernels of
#: 2^20 voxels ran ~1 ms, where the net times (a mode's minus the copy's) were within the
#: noise and one run's net ratio came out as 1.8e6.
SAMPLED = 1 << 20
BATCH = 1 << 23
RESOLUTION = 256
PAPER = {"correction_alone": 12.0, "overall": 1.85}


def opacity_batch(data: np.ndarray, n: int, rng) -> np.ndarray:
    """``[n, BATCH]`` opacities: n samples one voxel long along z at SAMPLED random
    positions, repeated to BATCH voxels."""

    nz, ny, nx = data.shape
    start = rng.random((SAMPLED, 3)) * np.array([nx - 1, ny - 1, nz - 2])
    steps = np.arange(n)[:, None, None] * np.array([0.0, 0.0, 1.0 / n])
    grid = Grid(data, np.eye(4))
    local = (start[None] + steps + 0.5) / np.array([nx, ny, nz])
    sampled = np.clip(grid.trilinear(local) / 255.0, 0.0, 1.0).astype(np.float32)
    return np.tile(sampled, (1, BATCH // SAMPLED))


def time_corrections(data: np.ndarray, repeats: int, rng) -> list[dict]:


    rows = []
    for n in CORRECTION_OVERSAMPLINGS:
        alphas = [mi.Float(row) for row in opacity_batch(data, n, rng)]
        dr.eval(alphas)
        times = {m: [] for m in MODES}
        for _ in range(repeats + 1):  # the first round compiles and is discarded
            for m in MODES:
                dr.sync_thread()
                start = time.perf_counter()
                out = CORRECTION_FUNCTIONS[m](alphas)
                if m == "none":  # identity: force the same read-N / write-N kernel (an
                    # opaque zero, since a literal `+ 0.0` is folded away)
                    zero = dr.opaque(mi.Float, 0.0)
                    out = [a + zero for a in out]
                dr.eval(out)
                dr.sync_thread()
                times[m].append(time.perf_counter() - start)
        median = {m: statistics.median(v[1:]) for m, v in times.items()}
        # the copy's own spread (3 median absolute deviations: one slow repeat, a first
        # touch of the outputs' pages, is not the noise)
        noise = 3.0 * statistics.median(abs(t - median["none"]) for t in times["none"][1:])
        net = {m: max(median[m] - median["none"], noise, 1e-9) for m in MODES}
        for m in MODES:
            rows.append({"table": "correction", "dataset": "engine batch", "oversampling": n,
                         "mode": m, "median_s": f"{median[m]:.5f}",
                         "net_s": f"{net[m]:.5f}" if m != "none" else "",
                         "net_resolved": (median[m] - median["none"] > noise
                                          if m != "none" else ""),
                         "ns_per_voxel": f"{1e9 * median[m] / BATCH:.2f}",
                         "lacroute_over_mode": f"{median['lacroute'] / median[m]:.3f}",
                         "lacroute_over_mode_net": (f"{net['lacroute'] / net[m]:.3f}"
                                                    if m != "none" else "")})
            print(rows[-1], flush=True)
    return rows


def dataset_scene(name: str, data: np.ndarray, spacing, correction: str, **options) -> dict:


    path = generated_dir() / f"table1_{name}.vol"
    if not path.exists():
        write_vol(path, data.astype(np.float32))
    extent = world_extent(data.shape[::-1], spacing)
    return {
        "type": "scene",
        "integrator": {
            "type": "opacorr", "correction": correction, "oversampling": OVERALL_N,
            "max_value": 255.0, **options,
            "volume": {"type": "gridvolume", "filename": str(path),
                       "to_world": mi.ScalarTransform4f().scale(extent.tolist())
                       .translate([-0.5, -0.5, -0.5])},
        },
        "sensor": orthographic_sensor(RESOLUTION),
    }


def time_overall(data_dir, repeats: int) -> list[dict]:


    volumes = {"marschner_lobb": (marschner_lobb_grid(64), (1.0, 1.0, 1.0))}
    for name, info in datasets.DATASETS.items():
        volumes[name] = (datasets.load_dataset(name, data_dir)[0], info.spacing)
    rows = []
    for name, (data, spacing) in volumes.items():
        scenes = {m: mi.load_dict(dataset_scene(name, data, spacing, **options))
                  for m, options in OVERALL_CONFIGS.items()}
        timings = time_interleaved(scenes, repeats)
        base = timings["lacroute"]["median"]
        for m in OVERALL_CONFIGS:
            rows.append({"table": "overall", "dataset": name, "oversampling": OVERALL_N,
                         "mode": m, "median_s": f"{timings[m]['median']:.5f}",
                         "lacroute_over_mode": f"{base / timings[m]['median']:.3f}"})
            print(rows[-1], flush=True)
    return rows


def summary(rows: list[dict]) -> dict:
    out = {}
    for m in OVERALL_CONFIGS:
        overall = [float(r["lacroute_over_mode"]) for r in rows
                   if r["table"] == "overall" and r["mode"] == m]
        alone = [r for r in rows if r["table"] == "correction" and r["mode"] == m
                 and r["oversampling"] == OVERALL_N]
        out[m] = {"overall_speedup_max": max(overall), "overall_speedup_mean":
                  float(np.mean(overall)), "overall_speedup_min": min(overall)}
        if alone:  # per-voxel corrections only
            out[m]["correction_alone_speedup_5x"] = float(alone[0]["lacroute_over_mode"])
            out[m]["correction_alone_speedup_5x_net"] = (
                float(alone[0]["lacroute_over_mode_net"]) if m != "none" else None)
    return out


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--data-dir", default=None)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    engine, _ = datasets.load_dataset("engine", args.data_dir)
    rows = time_corrections(engine.astype(np.float64), args.repeats,
                            np.random.default_rng(1))
    rows += time_overall(args.data_dir, args.repeats)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    result = summary(rows)
    run.finish([{k: r.get(k, "") for k in keys} for r in rows], paper=PAPER,
               speedup_of_each_mode_over_lacroute=result, batch_voxels=BATCH,
               resolution=RESOLUTION, repeats=args.repeats)
    for m, v in result.items():
        print(m, v)


if __name__ == "__main__":
    main()
