"""Volumes at real size: throughput, peak memory and load time from 128^3 up.

For each grid size (``--sizes``, default 128, 256, 512; 1024 on request), kind of data
(``random`` 8-bit noise, ``structured``: the engine resampled to the size) and lighting
(``gray``, ``shaded``), one fresh process loads the volume from an 8-bit ``.vol`` file (into
the packed 1-byte-a-voxel ``opacorr_grid``; ``--float32`` for a float32 ``.vol`` and Mitsuba's
``gridvolume``, the float32 storage),
renders it along +x, -x, +y, -y, +z, -z and an oblique view at N = 1 and 5 (lacroute,
``--resolution``^2, termination off, thin opacity ``max_value = 255 / 0.02`` so every ray
crosses the box), and reports per view and N the warm median render time and the samples per
second (rays x voxels along the ray x N, nominal), plus the process's peak RSS and the load
time (file read + scene load, incl. any precomputation). Empty-space skipping stays at its
default: the structured kind skips empty cells, and its nominal samples count the skipped ones.
The memory and load targets are recorded
in the JSON sidecar.

Outputs: figures/bench_scale.{png,csv,json} (``--float32``: bench_scale_float32.*).

Above 512^3 each view is rendered warm ``LARGE_REPEATS`` times. ``--float32`` measures the
float32 storage (a .vol, Mitsuba's gridvolume, the 16-byte gradient table).

Usage: python scripts/bench_scale.py [--sizes 128,256,512] [--resolution 512] [--repeats 3]
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mi_opacorr import harness

NAME = "bench_scale"
VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z", "30,20")
OVERSAMPLINGS = (1, 5)
OPACITY_SCALE = 0.02
KINDS = ("random", "structured")
TRANSFERS = ("gray", "shaded")
#: The memory and load-time targets on this machine.
TARGETS = {"rss_1024_gray_gib": 2.0, "rss_1024_shaded_gib": 4.0,
           "throughput_1024_over_128": 0.7, "views_within": 1.3, "load_s_per_gib": 2.0}
#: Warm renders per view above 512^3 (a shaded N = 5 render of 1024^3 takes seconds).
LARGE_REPEATS = 1


#: ``random16``: noise over a CT's 12-bit range, stored as 16-bit data (2 values a word, no
#: lookup tables: they are 8-bit grids').
CT_VALUE_MAX = 4095


def benchmark_data(kind: str, size: int) -> np.ndarray:
    """``size^3`` data ``[z, y, x]``: ``random`` 8-bit noise, ``random16`` 12-bit noise in
    16 bits, or ``structured``, the engine (8-bit) resampled by nearest neighbour."""
    from mi_opacorr import datasets

    if kind == "random":
        return np.random.default_rng(size).integers(0, 256, (size,) * 3, dtype=np.uint8)
    if kind == "random16":
        return np.random.default_rng(size).integers(0, CT_VALUE_MAX + 1, (size,) * 3,
                                                    dtype=np.uint16)
    engine, _ = datasets.load_dataset("engine")
    index = [np.minimum((np.arange(size) * n) // size, n - 1) for n in engine.shape]
    return engine[np.ix_(*index)].astype(np.uint8)


def make_volume(kind: str, size: int, path: Path, float32: bool) -> None:
    """:func:`benchmark_data` as a .vol, uint8 or float32."""
    from mi_opacorr.volumes import write_vol

    data = benchmark_data(kind, size)
    write_vol(path, data.astype(np.float32) if float32 else data, uint8=not float32)


def peak_rss_gib() -> float:
    """This process's own peak RSS (VmHWM). ``ru_maxrss`` is not it: a child created by fork
    + exec inherits the parent's high-water mark (the parent built a GiB-sized volume)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 2**20  # kB -> GiB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def child(path: str, transfer: str, n: int, resolution: int, repeats: int,
          float32: bool) -> dict:
    """One process, one scene (the volume loaded once, one camera per view): its load time,
    every view's render time, and the process's peak RSS at the end."""
    import drjit as dr
    import mitsuba as mi

    from mi_opacorr.volume_io import load_volume
    from mi_opacorr.volume_scenes import key_light, sensor

    start = time.perf_counter()
    volume = load_volume(path, mapped=not float32)  # packed in slabs from the file
    scene = {"type": "scene", "integrator": {
        "type": "opacorr", "volume": volume.plugin_dict(compact=not float32),
        "correction": "lacroute",
        "oversampling": n, "termination_threshold": 1.0, "max_value": 255.0 / OPACITY_SCALE,
        "transfer": transfer}, "light": key_light(volume, VIEWS[-1])}
    for i, view in enumerate(VIEWS):
        scene[f"view{i}"] = sensor(volume, view, (resolution, resolution))
    del volume  # the scene holds what it needs
    scene = mi.load_dict(scene)
    load_s = time.perf_counter() - start
    size = scene.integrator().resolution[0]
    out = {"load_s": load_s, "renders": []}
    for i, view in enumerate(VIEWS):
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            dr.eval(mi.render(scene, sensor=i))
            dr.sync_thread()
            times.append(time.perf_counter() - t0)
        median = statistics.median(times[1:])  # the first render compiles
        samples = resolution * resolution * size * n  # nominal: one box depth per ray
        out["renders"].append({"view": view, "oversampling": n, "median_s": median,
                               "msamples_per_s": samples / median / 1e6})
    out["peak_rss_gib"] = peak_rss_gib()
    return out


def plot(rows: list[dict], path) -> None:
    """Median samples/s over the views (bars: slowest to fastest view), the view spread and
    the peak RSS against the grid size, with the memory targets as dashed lines."""
    # here, not at the top: the measuring child processes should not load matplotlib
    import matplotlib.pyplot as plt

    from mi_opacorr.plots import goal_line

    fig, axes = plt.subplots(1, 3, figsize=(15, 4), constrained_layout=True)
    done = [r for r in rows if not r["error"]]
    keys = sorted({(r["kind"], r["transfer"], r["oversampling"]) for r in done})
    for k, key in enumerate(keys):
        sizes = sorted({r["size"] for r in done})
        per = [[float(r["msamples_per_s"]) for r in done
                if (r["kind"], r["transfer"], r["oversampling"]) == key and r["size"] == n]
               for n in sizes]
        median = [statistics.median(v) for v in per]
        label = f"{key[0]} {key[1]} N={key[2]}"
        axes[0].errorbar(sizes, median, [[m - min(v) for m, v in zip(median, per, strict=True)],
                                         [max(v) - m for m, v in zip(median, per, strict=True)]],
                         marker="o", capsize=3, color=f"C{k}", label=label)
        axes[1].plot(sizes, [max(v) / min(v) for v in per], marker="o", color=f"C{k}",
                     label=label)
        rss = [next(float(r["peak_rss_gib"]) for r in done
                    if (r["kind"], r["transfer"], r["oversampling"]) == key and r["size"] == n)
               for n in sizes]
        axes[2].plot(sizes, rss, marker="o", color=f"C{k}", label=label)
    goal_line(axes[1], TARGETS["views_within"], "target: views within 1.3x")
    goal_line(axes[2], TARGETS["rss_1024_gray_gib"], "target at 1024^3, gray")
    goal_line(axes[2], TARGETS["rss_1024_shaded_gib"], "target at 1024^3, shaded")
    for ax, label in zip(axes, ("M samples/s (median over 7 views)",
                                "fastest / slowest view", "peak RSS [GiB]"), strict=True):
        ax.set_xscale("log", base=2)
        ax.set_xticks(sorted({r["size"] for r in done}),
                      [f"{n}^3" for n in sorted({r["size"] for r in done})])
        ax.minorticks_off()
        ax.set_xlabel("grid")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser) -> None:
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--transfers", default=",".join(TRANSFERS))
    parser.add_argument("--float32", action="store_true",
                        help="float32 .vol and gridvolume (the float32 storage)")
    parser.add_argument("--child", nargs=3, metavar=("VOL", "TRANSFER", "N"),
                        help="internal: one measuring process")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    if args.child:
        print(json.dumps(child(args.child[0], args.child[1], int(args.child[2]),
                               args.resolution, args.repeats, args.float32)))
        return
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            for kind in args.kinds.split(","):
                path = Path(tmp) / f"{kind}_{size}.vol"
                make_volume(kind, size, path, args.float32)
                for transfer, n in ((t, n) for t in args.transfers.split(",")
                                    for n in OVERSAMPLINGS):
                    result = subprocess.run(
                        [sys.executable, __file__, "--child", str(path), transfer, str(n),
                         "--resolution", str(args.resolution),
                         "--repeats", str(args.repeats if size <= 512 else LARGE_REPEATS),
                         "--variant", args.variant] + ["--float32"] * args.float32,
                        capture_output=True, text=True)
                    if result.returncode:
                        rows.append({"size": size, "kind": kind, "transfer": transfer,
                                     "view": "", "oversampling": n,
                                     "error": result.stderr.strip().splitlines()[-1][:200]})
                        print(rows[-1], flush=True)
                        continue
                    r = json.loads(result.stdout.strip().splitlines()[-1])
                    for render in r["renders"]:
                        rows.append({"size": size, "kind": kind, "transfer": transfer,
                                     "view": render["view"],
                                     "oversampling": render["oversampling"],
                                     "median_ms": f"{1e3 * render['median_s']:.1f}",
                                     "msamples_per_s": f"{render['msamples_per_s']:.0f}",
                                     "peak_rss_gib": f"{r['peak_rss_gib']:.2f}",
                                     "load_s": f"{r['load_s']:.2f}", "error": ""})
                    print(rows[-len(r["renders"])], flush=True)
                path.unlink()
    run.finish(rows, plot=lambda path: plot(rows, path), resolution=args.resolution,
               suffix="_float32" if args.float32 else "",
               repeats=args.repeats, float32=args.float32, opacity_scale=OPACITY_SCALE,
               targets=TARGETS)


if __name__ == "__main__":
    main()
