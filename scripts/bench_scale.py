"""Volumes at real size: throughput, peak memory and load time from 128^3 up.

For each grid size (``--sizes``, default 128, 256, 512; 1024 on request), kind of data
(``random`` 8-bit noise, ``structured``: the engine resampled to the size) and lighting
(``gray``, ``shaded``), one fresh process loads the volume from an 8-bit ``.vol`` file (into
the packed 1-byte-a-voxel ``opacorr_grid``; ``--float32`` for a float32 ``.vol`` and Mitsuba's
``gridvolume``, as before issue 18),
renders it along +x, -x, +y, -y, +z, -z and an oblique view at N = 1 and 5 (lacroute,
``--resolution``^2, termination off, thin opacity ``max_value = 255 / 0.02`` so every ray
crosses the box), and reports per view and N the warm median render time and the samples per
second (rays x voxels along the ray x N, nominal), plus the process's peak RSS and the load
time (file read + scene load, incl. any precomputation). Empty-space skipping stays at its
default: the structured kind skips empty cells, and its nominal samples count the skipped ones.
The targets of issue #18 are recorded
in the JSON sidecar.

Outputs: figures/bench_scale.{csv,json}.

Above 512^3 each view is rendered warm ``LARGE_REPEATS`` times. ``--float32`` measures the
storage before issue 18 (float32 .vol, Mitsuba's gridvolume, the 16-byte gradient table).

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
#: Warm renders per view above 512^3 (a shaded N = 5 render of 1024^3 takes seconds).
LARGE_REPEATS = 1


def make_volume(kind: str, size: int, path: Path, float32: bool) -> None:
    """An 8-bit grid of ``size^3`` as a .vol (random noise, or the engine resampled by nearest
    neighbour), uint8 or float32."""
    from mi_opacorr import datasets
    from mi_opacorr.volumes import write_vol

    if kind == "random":
        data = np.random.default_rng(size).integers(0, 256, (size,) * 3, dtype=np.uint8)
    else:
        engine, _ = datasets.load_dataset("engine")
        index = [np.minimum((np.arange(size) * n) // size, n - 1) for n in engine.shape]
        data = engine[np.ix_(*index)].astype(np.uint8)
    write_vol(path, data.astype(np.float32) if float32 else data, uint8=not float32)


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
    out["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return out


def configure(parser) -> None:
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--transfers", default=",".join(TRANSFERS))
    parser.add_argument("--float32", action="store_true",
                        help="float32 .vol and gridvolume (the storage before issue 18)")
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
    run.finish(rows, resolution=args.resolution, repeats=args.repeats, float32=args.float32,
               opacity_scale=OPACITY_SCALE, targets={
                   "rss_1024_gray_gib": 2.0, "rss_1024_shaded_gib": 4.0,
                   "throughput_1024_over_128": 0.7, "views_within": 1.3,
                   "load_s_per_gib": 2.0})


if __name__ == "__main__":
    main()
