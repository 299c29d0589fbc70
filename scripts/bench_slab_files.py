"""What a slab worker holds when its slab comes from a compressed file or a TIFF stack.

One generated ``--size``^3 8-bit volume (smooth waves, deterministic) written as raw, as a
gzip NRRD and as a folder of TIFF slices; for K in ``--bricks`` on a local Ray cluster of K
CPUs: each slab actor's peak RSS (VmHWM) after it has read and packed its slab
(:mod:`mi_opacorr.slab_files`: raw mapped, NRRD decompressed sequentially keeping its
layers, TIFF by pages), against the target 1.2 x volume / K + the image, above an idle
actor's own memory (:func:`mi_opacorr.bricks.worker_baseline_rss`: an actor that has
rendered an 8^3 volume - Python, Ray's worker, Mitsuba and its plugins, Dr.Jit, LLVM),
kernels from a warm cache, and the frame's max difference from the
raw file's bricked render (the same volume: 0).

Outputs: figures/bench_slab_files.{csv,json}.

Usage: python scripts/bench_slab_files.py [--size 512] [--bricks 2,4] [--resolution 256]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from mi_opacorr import cpu, harness
from mi_opacorr.bricks import BrickedRenderer, worker_baseline_rss

NAME = "bench_slab_files"
VIEW = "30,20"
MEMORY_FACTOR = 1.2


def volume(size: int) -> np.ndarray:
    z, y, x = np.meshgrid(*(np.linspace(0.0, 6.0, size, dtype=np.float32),) * 3,
                          indexing="ij", sparse=True)
    wave = np.sin(x) * np.cos(1.3 * y) + np.sin(0.7 * z + x * y * 0.1)
    return np.clip(127.5 + 60.0 * wave, 0, 255).astype(np.uint8)


def write(folder: Path, data: np.ndarray) -> dict:
    import nrrd
    import tifffile
    raw = folder / "v.raw"
    data.tofile(raw)
    nrrd.write(str(folder / "v.nrrd"), data, {"encoding": "gzip"}, index_order="C")
    stack = folder / "stack"
    stack.mkdir()
    for k, plane in enumerate(data):
        tifffile.imwrite(str(stack / f"z{k:04d}.tif"), plane)
    size = data.shape[0]
    return {"raw": (raw, {"dims": (size,) * 3, "dtype": "uint8"}),
            "gzip NRRD": (folder / "v.nrrd", {}), "TIFF stack": (stack, {})}


def warm_kernel_cache(raw: tuple, bricks: int, resolution: int) -> None:
    """One frame of the K slabs before any is measured: their kernels (each slab's faces
    are its kernel's constants) then come from Dr.Jit's disk cache, as on a second render
    (a worker compiling them on an empty cache holds LLVM's memory a moment)."""
    path, options = raw
    with BrickedRenderer(path, bricks, load_options=options,
                         termination_threshold=1.0) as renderer:
        renderer.render(VIEW, (resolution,) * 2)


def configure(parser) -> None:
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--bricks", default="2,4")
    parser.add_argument("--resolution", type=int, default=256)


def main() -> None:
    import ray
    run = harness.start(NAME, __doc__, configure)
    size, resolution = run.args.size, run.args.resolution
    rows = []
    with tempfile.TemporaryDirectory(prefix="slab-files-") as tmp:
        files = write(Path(tmp), volume(size))
        for k in (int(v) for v in run.args.bricks.split(",")):
            ray.init(num_cpus=k, include_dashboard=False, log_to_driver=False)
            try:
                idle = worker_baseline_rss(ray, VIEW)
                warm_kernel_cache(files["raw"], k, resolution)
                images = {}
                for kind, (path, options) in files.items():
                    with BrickedRenderer(path, k, load_options=options,
                                         termination_threshold=1.0) as renderer:
                        images[kind] = renderer.render(VIEW, (resolution,) * 2)
                        peaks = renderer.peak_rss()
                    target = MEMORY_FACTOR * size**3 / k + resolution**2 * 16
                    rows.append({
                        "format": kind, "bricks": k, "size": size,
                        "max_actor_rss_mib": f"{max(peaks) / 2**20:.0f}",
                        "idle_actor_rss_mib": f"{idle / 2**20:.0f}",
                        "above_idle_mib": f"{(max(peaks) - idle) / 2**20:.0f}",
                        "target_mib": f"{target / 2**20:.0f}",
                        "above_idle_over_target": f"{(max(peaks) - idle) / target:.2f}",
                        "meets_target": "yes" if max(peaks) - idle <= target else "no",
                        "max_abs_difference_raw":
                            f"{np.abs(images[kind] - images['raw']).max():.1e}",
                        "cpu": cpu.describe()})
                    print(rows[-1], flush=True)
            finally:
                ray.shutdown()
    run.finish(rows, resolution=resolution, memory_factor=MEMORY_FACTOR)


if __name__ == "__main__":
    main()
