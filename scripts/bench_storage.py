"""Storage type of the grid: float32 gathers against uint8 and float16 gathers, measured.

Storage in the data's own type: this measures what the gathers themselves
cost before that is built: random 8-bit data at 256^3 and 512^3, lacroute N = 2, 512^2,
termination off, views -z and -x; the integrator's trilinear gathers read its float32 grid,
or (swapped in for this benchmark, as bench_optimizations swaps in volume.eval_1) a uint8 or
float16 copy of the same values, converted to float32 after the gather, or ``packed_u32``:
one 32-bit word per voxel holding the 8-bit values of its xy-face corners (x, y), (x+1, y),
(x, y+1), (x+1, y+1), so a trilinear lookup takes 2 gathers instead of 8 (4 bytes a voxel);
and ``opacorr_grid``: what was built from these measurements, the packed grid in 8^3 bricks of
32-bit words holding 4 voxels each (1 byte a voxel), as ``Volume.plugin_dict()`` makes it.
Warm, round-robin, median of ``--repeats``; the images must be identical (8-bit values are
exact in all of them).

Outputs: figures/bench_storage.{csv,json}.

Usage: python scripts/bench_storage.py [--repeats 5]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

import mi_opacorr.grid as grid_module
from mi_opacorr import harness
from mi_opacorr.volume_io import Volume
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_storage"
SIZES = (256, 512)
VIEWS = ("-z", "-x", "30,20")
BYTES = {"float32": 4, "uint8": 1, "float16": 2, "packed_u32": 4, "opacorr_grid": 1}


def packed_faces(data: np.ndarray) -> np.ndarray:
    """Per voxel, the 8-bit values of its xy-face corners packed in one uint32 (clamped at
    the +x and +y borders, as the trilinear lookup clamps)."""
    x1 = np.concatenate([data[:, :, 1:], data[:, :, -1:]], axis=2)
    y1 = np.concatenate([data[:, 1:, :], data[:, -1:, :]], axis=1)
    xy1 = np.concatenate([x1[:, 1:, :], x1[:, -1:, :]], axis=1)
    corners = (data, x1, y1, xy1)
    return sum(c.astype(np.uint32) << (8 * k) for k, c in enumerate(corners)).ravel()


def copies(data: np.ndarray) -> dict:
    flat = data.ravel()
    out = {"uint8": mi.UInt8(flat), "float16": mi.Float16(flat.astype(np.float16)),
           "packed_u32": mi.UInt32(packed_faces(data))}
    dr.eval(*out.values())
    return out


def packed_trilinear(grid, table, plain):
    """A Grid.trilinear that reads ``table`` (packed_u32) with 2 gathers, else ``plain``."""

    def trilinear(data, g, width=1):
        if data is not table:
            return plain(data, g, width)
        index, (fx, fy, fz) = grid.cell(g)

        def face(i):
            word = dr.gather(mi.UInt32, table, i)
            c = [mi.Float((word >> (8 * k)) & 0xFF) for k in range(4)]
            return dr.lerp(dr.lerp(c[0], c[1], fx), dr.lerp(c[2], c[3], fx), fy)

        return dr.lerp(face(index), face(index + grid.corner_strides[2]), fz)

    return trilinear


def measure(size: int, view: str, repeats: int) -> list[dict]:
    data = np.random.default_rng(size).integers(0, 256, (size,) * 3).astype(np.uint8)
    settings = {"correction": "lacroute", "oversampling": 2, "termination_threshold": 1.0,
                "max_value": 255.0 / 0.02}
    float32 = volume_scene(Volume(data), view, (512, 512), **settings)
    float32["integrator"]["volume"] = Volume(data).plugin_dict(compact=False)
    scene = mi.load_dict(float32)
    # what was built: the packed, bricked grid (1 byte a voxel), rendered in the same rounds
    packed_scene = mi.load_dict(volume_scene(Volume(data), view, (512, 512), **settings))
    grid = scene.integrator().grid
    tables = {"float32": grid.data(), **copies(data)}
    plain = grid_module.gather
    plain_trilinear = grid.trilinear
    packed = packed_trilinear(grid, tables["packed_u32"], plain_trilinear)

    def gather(table, index, width=1):
        if table is tables["uint8"]:
            return mi.Float(dr.gather(mi.UInt8, table, index))
        if table is tables["float16"]:
            return mi.Float(dr.gather(mi.Float16, table, index))
        return plain(table, index, width)

    times = {kind: [] for kind in (*tables, "opacorr_grid")}
    images = {}
    grid_module.gather = gather
    try:
        for _ in range(repeats + 1):  # the first round compiles
            for kind, table in tables.items():
                grid.data = lambda table=table: table
                grid.trilinear = packed if kind == "packed_u32" else plain_trilinear
                start = time.perf_counter()
                image = mi.render(scene)
                dr.eval(image)
                dr.sync_thread()
                times[kind].append(time.perf_counter() - start)
                images[kind] = np.asarray(image)
            start = time.perf_counter()
            image = mi.render(packed_scene)
            dr.eval(image)
            dr.sync_thread()
            times["opacorr_grid"].append(time.perf_counter() - start)
            images["opacorr_grid"] = np.asarray(image)
    finally:
        grid_module.gather = plain
        grid.trilinear = plain_trilinear
    base = statistics.median(times["float32"][1:])
    return [{"size": size, "view": view, "storage": kind, "bytes_per_voxel": BYTES[kind],
             "median_ms": f"{1e3 * statistics.median(t[1:]):.1f}",
             "over_float32": f"{statistics.median(t[1:]) / base:.2f}",
             "same_image": bool(np.array_equal(images[kind], images["float32"]))}
            for kind, t in times.items()]


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--repeats", type=int,
                                                                default=5))
    rows = []
    for size in SIZES:
        for view in VIEWS:
            rows += measure(size, view, run.args.repeats)
            for r in rows[-5:]:
                print(r, flush=True)
    run.finish(rows, repeats=run.args.repeats)


if __name__ == "__main__":
    main()
