"""Sort-last bricks at scale: one volume rendered as K slabs on a local Ray cluster.

A generated ``--size``^3 8-bit volume (2048^3: 8 GiB; smooth structure, written once to
``scenes/generated/``), gray Eq 7 with a thin ramp (no ray terminates, so every slab
matters), lacroute N = 2, the oblique view 30,20 (rays cross the slabs), ``--resolution``^2.
For each K in ``--bricks``, on a fresh local cluster of K CPUs (its actors ran only this
K's work): the time to start the actors (each reads and packs its slab), the first frame
(kernel compile included), the warm frames (median of ``--repeats``), of which the slabs'
shares and the driver's compositing and splat; each actor's peak RSS (VmHWM) against the
target 1.2 x volume / K + the image, and against that plus an idle actor's own memory
(:func:`mi_opacorr.bricks.worker_baseline_rss`: an actor that has rendered an 8^3 volume -
Python, Ray's worker, Mitsuba and its plugins, Dr.Jit, LLVM); the image's max
difference from the single-process render (``mi-opacorr render``'s scene in a process of
its own, whose peak RSS and times are recorded too). The machine has 2 cores: K actors
share them, so frame times show overheads, not a cluster's speed-up.

Outputs: figures/bench_bricks.{png,csv,json}, and bench_bricks_cluster.csv: what n nodes of M
GiB would render at the bytes per voxel the K = 8 slabs took here.

Usage: python scripts/bench_bricks.py [--size 2048] [--bricks 1,2,4,8] [--resolution 512]
       [--repeats 2]
"""

from __future__ import annotations

import csv
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import matplotlib
import numpy as np

from mi_opacorr import harness
from mi_opacorr.bricks import BrickedRenderer, worker_baseline_rss
from mi_opacorr.outputs import write_csv
from mi_opacorr.scenes import generated_dir

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_bricks"
VIEW = "30,20"
SLAB = 64  # layers generated at a time
MEMORY_FACTOR = 1.2  # the memory target: 1.2 x volume / K + the image
TERMINATION_FREE_DEPTH = 4.0  # opacity per voxel 4 / size: mean transmittance >= e^-2


def parameters(size: int) -> dict:
    return {"correction": "lacroute", "oversampling": 2, "termination_threshold": 1.0,
            "max_value": 255.0 * size / TERMINATION_FREE_DEPTH}


def generate(size: int) -> Path:
    """``size``^3 uint8: a sum of three smooth waves and a ripple (deterministic)."""
    path = generated_dir() / f"{NAME}_{size}.raw"
    if path.exists() and path.stat().st_size == size**3:
        return path
    axis = np.arange(size)
    wave = [(42 * (1 + np.sin(2 * np.pi * axis / p))).astype(np.uint8) for p in (611, 457, 389)]
    with open(path, "wb") as f:
        for z0 in range(0, size, SLAB):
            z = axis[z0:z0 + SLAB]
            slab = (wave[2][z][:, None, None] + wave[1][None, :, None]
                    + wave[0][None, None, :]).astype(np.uint8)
            slab += ((z[:, None, None] + axis[None, :, None]) % 7).astype(np.uint8)
            slab.tofile(f)
    return path


SINGLE = """
import json, resource, sys, time
import numpy as np, mitsuba as mi
import mi_opacorr
mi_opacorr.set_variant("llvm_ad_rgb")
path, size, resolution, out, params = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), \\
    sys.argv[4], json.loads(sys.argv[5])
t0 = time.perf_counter()
volume = mi_opacorr.load_volume(path, dims=(size,) * 3, dtype="uint8", mapped=True)
scene = mi.load_dict(mi_opacorr.volume_scene(volume, "30,20", (resolution,) * 2, **params))
load = time.perf_counter() - t0
times = []
for _ in range(3):
    t = time.perf_counter()
    image = np.asarray(mi.render(scene))
    times.append(time.perf_counter() - t)
np.save(out, image)
print(json.dumps({"load_s": load, "first_s": times[0], "warm_s": min(times[1:]),
                  "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def single_process(path: Path, size: int, resolution: int, out: Path) -> dict:
    result = subprocess.run([sys.executable, "-c", SINGLE, str(path), str(size),
                             str(resolution), str(out), json.dumps(parameters(size))],
                            capture_output=True, text=True, check=True)
    # the JSON line; Mitsuba's log lines (they reach the pipe at exit, after Python's, and
    # a colour code may lead the JSON's line) shown
    lines = result.stdout.splitlines()
    for line in lines:
        if not line.rstrip().endswith("}"):
            print(f"single process: {line}", file=sys.stderr)
    last = next(line for line in reversed(lines) if line.rstrip().endswith("}"))
    return json.loads(last[last.index("{"):])


def bricked(path: Path, size: int, k: int, resolution: int, repeats: int) -> dict:
    import ray

    ray.init(num_cpus=k, include_dashboard=False, log_to_driver=False)
    try:
        idle = worker_baseline_rss(ray, VIEW)
        t0 = time.perf_counter()
        renderer = BrickedRenderer(path, k, load_options={"dims": (size,) * 3,
                                                          "dtype": "uint8"},
                                   **parameters(size))
        ray.get([a.peak_rss.remote() for a in renderer.actors])  # the slabs are packed
        start_s = time.perf_counter() - t0
        t = time.perf_counter()
        renderer.render(VIEW, (resolution,) * 2)
        first_s = time.perf_counter() - t
        frames = []
        for _ in range(repeats):
            timings = {}
            t = time.perf_counter()
            image = renderer.render(VIEW, (resolution,) * 2, timings=timings)
            frames.append((time.perf_counter() - t, timings))
        peaks = renderer.peak_rss()
        renderer.close()
    finally:
        ray.shutdown()
    frame = statistics.median(f for f, _ in frames)
    return {"image": image, "start_s": start_s, "first_s": first_s, "frame_s": frame,
            "shares_s": statistics.median(t["shares_s"] for _, t in frames),
            "composite_s": statistics.median(t["composite_s"] for _, t in frames),
            "peaks": peaks, "idle": idle}


def compute(size: int, counts: list[int], resolution: int, repeats: int, tmp: Path) -> list:
    path = generate(size)
    volume_bytes = size**3
    image_bytes = resolution**2 * 4 * 4  # the image's L, T in float32
    single = single_process(path, size, resolution, tmp / "single.npy")
    reference = np.load(tmp / "single.npy")
    rows = [{"bricks": 0, "layout": "single process", "start_s": f"{single['load_s']:.2f}",
             "first_frame_s": f"{single['first_s']:.2f}",
             "frame_s": f"{single['warm_s']:.3f}", "shares_s": "", "composite_s": "",
             "peak_rss_gib": f"{single['peak_rss'] / 2**30:.2f}", "idle_actor_gib": "",
             "target_gib": f"{(MEMORY_FACTOR * volume_bytes + image_bytes) / 2**30:.2f}",
             "meets_target": yes(single["peak_rss"] <= MEMORY_FACTOR * volume_bytes
                                 + image_bytes),
             "above_idle_meets_target": "", "max_abs_difference": "0"}]
    for k in counts:
        r = bricked(path, size, k, resolution, repeats)
        target = MEMORY_FACTOR * volume_bytes / k + image_bytes
        rows.append({"bricks": k, "layout": "slab actors", "start_s": f"{r['start_s']:.2f}",
                     "first_frame_s": f"{r['first_s']:.2f}", "frame_s": f"{r['frame_s']:.3f}",
                     "shares_s": f"{r['shares_s']:.3f}",
                     "composite_s": f"{r['composite_s']:.3f}",
                     "peak_rss_gib": f"{max(r['peaks']) / 2**30:.2f}",
                     "idle_actor_gib": f"{r['idle'] / 2**30:.2f}",
                     "target_gib": f"{target / 2**30:.2f}",
                     "meets_target": yes(max(r["peaks"]) <= target),
                     "above_idle_meets_target": yes(max(r["peaks"]) - r["idle"] <= target),
                     "max_abs_difference": f"{np.abs(r['image'] - reference).max():.1e}"})
        print(rows[-1], flush=True)
    return rows


def yes(condition: bool) -> str:
    return "yes" if condition else "no"


#: Node memories (GiB) and node counts of the cluster table (bench_bricks_cluster.csv).
NODE_GIB = (64, 256)
NODES = (4, 16, 64)


def cluster_rows(rows: list[dict], size: int) -> list[dict]:
    """What n nodes of M GiB render, from the measured K = 8 slab: a node holds M minus an
    actor's own memory, at the measured bytes per voxel of a slab (words, apron, buffers)."""
    k8 = next(r for r in rows if int(r["bricks"]) == max(int(q["bricks"]) for q in rows))
    k, idle = int(k8["bricks"]), float(k8["idle_actor_gib"])
    per_voxel = (float(k8["peak_rss_gib"]) - idle) * 2**30 / (size**3 / k)
    out = []
    for memory in NODE_GIB:
        voxels = (memory - idle) * 2**30 / per_voxel
        for n in NODES:
            out.append({"node_gib": memory, "nodes": n,
                        "bytes_per_voxel": f"{per_voxel:.3f}",
                        "gib_8bit": f"{n * voxels / 2**30:.0f}",
                        "cube_side_8bit": int((n * voxels) ** (1 / 3)),
                        "frame_transfer_mib_512": f"{n * 512**2 * 16 / 2**20:.0f}"})
    return out


def plot(rows: list[dict], path) -> None:
    ks = [r for r in rows if r["bricks"]]
    x = [r["bricks"] for r in ks]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    a.plot(x, [float(r["peak_rss_gib"]) for r in ks], "o-", label="peak RSS per actor")
    a.plot(x, [float(r["target_gib"]) for r in ks], "k--", label="target 1.2 x volume / K")
    a.plot(x, [float(r["target_gib"]) + float(r["idle_actor_gib"]) for r in ks], "k:",
           label="target + an idle actor's own")
    a.set_xscale("log", base=2)
    a.set_yscale("log")
    a.set_xlabel("slabs K (actors)")
    a.set_ylabel("GiB")
    a.legend(fontsize=8)
    b.plot(x, [float(r["frame_s"]) for r in ks], "o-", label="frame (warm)")
    b.plot(x, [float(r["shares_s"]) for r in ks], "s-", label="slabs' shares")
    b.plot(x, [float(r["composite_s"]) for r in ks], "^-", label="driver: composite + splat")
    single = rows[0]
    b.axhline(float(single["frame_s"]), color="gray", ls="--", label="single process")
    b.set_xscale("log", base=2)
    b.set_xlabel("slabs K (actors), 2 cores")
    b.set_ylabel("seconds")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser) -> None:
    parser.add_argument("--size", type=int, default=2048)
    parser.add_argument("--bricks", default="1,2,4,8")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--cluster-only", action="store_true",
                        help="only rewrite bench_bricks_cluster.csv from bench_bricks.csv")


def main() -> None:
    import tempfile

    run = harness.start(NAME, __doc__, configure)
    args = run.args
    if args.cluster_only:
        with open(run.path()) as f:
            write_csv(run.path("_cluster"), cluster_rows(list(csv.DictReader(f)), args.size))
        return
    with tempfile.TemporaryDirectory() as tmp:
        rows = compute(args.size, [int(k) for k in args.bricks.split(",")], args.resolution,
                       args.repeats, Path(tmp))
    write_csv(run.path("_cluster"), cluster_rows(rows, args.size))
    run.finish(rows, plot=lambda path: plot(rows, path), size=args.size,
               volume_gib=args.size**3 / 2**30, view=VIEW, parameters=parameters(args.size),
               per_frame_transfer=f"K x {args.resolution}^2 x (RGB + T) float32")


if __name__ == "__main__":
    main()
