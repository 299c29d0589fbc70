"""What a lookup's reads cost on this CPU: their gather instructions, their width, the table's
bytes, and keeping the last cell's words.

The oblique view is bound by its reads (bench_view_bound). This asks which property of the
reads sets their cost, with the render's own shapes of reads and none of its arithmetic:
orthographic rays through an ``--size``^3 grid of random words, in the tiled render's lane
order (the calibration rays of :mod:`mi_opacorr.calibration`, every tile of a 512^2 frame), one
sample every 1/N voxel from the box entry, each sample's cell reading its words and adding
them (one kernel a frame, warm medians of ``--repeats`` interleaved runs). The variants:

- gray (a trilinear lookup): ``face words``, the two x faces' words (two 32-bit gathers,
  4 bytes a voxel, what the render reads); ``cell words``, one 64-bit word (8 bytes a voxel:
  on AVX2 a 64-bit gather fills 4 lanes, so two instructions a packet as well); ``one face
  word``, the lower face alone (half the instructions: what the face shift reads a step);
  ``face words, last cell kept``, the face words read only where a lane's cell changed (a
  symbolic if around the gathers, the render's corner reuse);
- shaded (a lookup and its gradient, 10 words a sample): ``face + gradient words``, the two
  face words and the 8 corners' gradient words (two 4-byte tables, what the render reads);
  ``face + gradient pairs``, the gradient words of x-neighbour corners in one 64-bit word
  (4 of them: the same instruction count on AVX2, half the elements); ``face records``, one
  table of 8 words a voxel holding a face's word and its 4 gradient words (10 reads from
  2 adjacent 32-byte records: fewer cache lines, 32 bytes a voxel).

``gathers_per_packet`` counts a packet's gather instructions a sample on this CPU's vector
width (a 64-bit gather fills half the lanes of a 32-bit one); ``over_reference`` is a
variant's time over the render's own reads (face words; face + gradient words) in the same
view and N.

Outputs: figures/bench_read_cost.{csv,json,png}.

Usage: python scripts/bench_read_cost.py [--size 256] [--oversamplings 2,5] [--repeats 5]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import calibration, cpu, harness
from mi_opacorr.grid import box_interval

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_read_cost"
#: The views: along -z, and the oblique 30,20 (the calibration's grid-space directions).
VIEWS = {"-z": calibration.CALIBRATION_VIEWS[0], "30,20": calibration.CALIBRATION_VIEWS[2]}
#: A 512^2 frame's tiles (32 x 32 rays each): the calibration rays over the whole image.
FRAME_TILES = (512 // calibration.TILE) ** 2
#: Words of a face record (``face records``): the face word, 4 gradient words, padding to 32 B.
RECORD_WORDS = 8
#: variant -> (transfer, 32-bit words a sample, 64-bit words a sample, table bytes a voxel)
VARIANTS = {
    "face words": ("gray", 2, 0, 4),
    "cell words": ("gray", 0, 1, 8),
    "one face word": ("gray", 1, 0, 4),
    "face words, last cell kept": ("gray", 2, 0, 4),
    "face + gradient words": ("shaded", 10, 0, 8),
    "face + gradient pairs": ("shaded", 2, 4, 12),
    "face records": ("shaded", 10, 0, 4 * RECORD_WORDS),
}
REFERENCE = {"gray": "face words", "shaded": "face + gradient words"}


def tables(size: int) -> dict:
    """Random words of each table the variants read, one entry a voxel (records: 8)."""
    rng = np.random.default_rng(size)
    voxels = size**3

    def words(count, bits=32):
        high = 2**31 if bits == 32 else 2**62
        values = rng.integers(0, high, count, dtype=np.uint32 if bits == 32 else np.uint64)
        return mi.UInt32(values) if bits == 32 else mi.UInt64(values)
    return {"faces": words(voxels), "gradients": words(voxels),
            "cells": words(voxels, 64), "pairs": words(voxels, 64),
            "records": words(RECORD_WORDS * voxels)}


def reads(variant: str, t: dict, base, strides) -> mi.UInt32:
    """The words a sample of ``variant`` reads at its cell's lower corner ``base``, summed."""
    sy, sz = strides
    u32, u64 = mi.UInt32, mi.UInt64
    if variant in ("face words", "face words, last cell kept"):
        return dr.gather(u32, t["faces"], base) + dr.gather(u32, t["faces"], base + 1)
    if variant == "one face word":
        return dr.gather(u32, t["faces"], base)
    if variant == "cell words":
        word = dr.gather(u64, t["cells"], base)
        return u32(word & 0xFFFFFFFF) + u32(word >> 32)
    corners = [dy * sy + dz * sz for dz in (0, 1) for dy in (0, 1)]
    total = dr.gather(u32, t["faces"], base) + dr.gather(u32, t["faces"], base + 1)
    if variant == "face + gradient words":
        for c in corners:
            total += dr.gather(u32, t["gradients"], base + c)
            total += dr.gather(u32, t["gradients"], base + c + 1)
        return total
    if variant == "face + gradient pairs":
        for c in corners:
            pair = dr.gather(u64, t["pairs"], base + c)
            total += u32(pair & 0xFFFFFFFF) + u32(pair >> 32)
        return total
    total = u32(0)  # face records: the lower and upper face's word and 4 gradient words
    for ex in (0, 1):
        for w in range(5):
            total += dr.gather(u32, t["records"], RECORD_WORDS * (base + ex) + w)
    return total


@dr.syntax
def march(variant: str, t: dict, size: int, ray: mi.Ray3f, n: int) -> mi.UInt32:
    """Every sample of each ray (1/n voxel apart from the box entry) reads its cell's words."""
    strides = (size, size * size)
    o, d = ray.o, ray.d
    t_enter, t_exit = box_interval(o, d, [-0.5] * 3, [size - 0.5] * 3)
    t_enter = dr.maximum(t_enter, 0.0)
    count = mi.UInt32(dr.maximum(dr.floor((t_exit - t_enter) * n), 0.0))
    k, total = mi.UInt32(0), mi.UInt32(0)
    key, held = mi.UInt32(0xFFFFFFFF), mi.UInt32(0)
    while k < count:
        g = o + d * (t_enter + (mi.Float(k) + 0.5) / n)
        cell = [dr.clip(mi.UInt32(dr.maximum(c, 0.0)), 0, size - 2) for c in g]
        base = cell[0] + cell[1] * strides[0] + cell[2] * strides[1]
        if dr.hint(variant == "face words, last cell kept", mode="scalar"):
            held = dr.if_stmt((base, held), base != key,
                              lambda b, h: reads(variant, t, b, strides),
                              lambda b, h: h, label="read_cost_reuse")
            key = mi.UInt32(base)
            total += held
        else:
            total += reads(variant, t, base, strides)
        k += 1
    return total


def gathers_per_packet(variant: str) -> int:
    """A packet's gather instructions a sample: a 64-bit gather fills half the lanes."""
    _, words32, words64, _ = VARIANTS[variant]
    return words32 + 2 * words64


def measure(size: int, oversamplings: list[int], repeats: int) -> list[dict]:
    t = tables(size)
    to_grid = np.eye(4)
    rows = []
    for view, direction in VIEWS.items():
        ray = calibration.calibration_rays(to_grid, (size,) * 3, direction, FRAME_TILES)
        for n in oversamplings:
            runs = {v: (lambda v=v, ray=ray, n=n: march(v, t, size, ray, n)) for v in VARIANTS}
            for run in runs.values():  # compile, apart
                dr.eval(run())
                dr.sync_thread()
            times = {v: [] for v in runs}
            for _ in range(repeats):
                for v, run in runs.items():
                    start = time.perf_counter()
                    dr.eval(run())
                    dr.sync_thread()
                    times[v].append(1e3 * (time.perf_counter() - start))
            medians = {v: statistics.median(ms) for v, ms in times.items()}
            for v, ms in medians.items():
                transfer, _, _, table_bytes = VARIANTS[v]
                rows.append({"size": size, "view": view, "oversampling": n, "transfer": transfer,
                             "variant": v, "gathers_per_packet": gathers_per_packet(v),
                             "table_bytes_per_voxel": table_bytes, "median_ms": f"{ms:.1f}",
                             "over_reference": f"{ms / medians[REFERENCE[transfer]]:.2f}",
                             "cpu": cpu.describe()})
                print(rows[-1], flush=True)
    return rows


def plot(rows: list[dict], path) -> None:
    groups = list(dict.fromkeys((r["view"], r["oversampling"]) for r in rows))
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.6),
                             constrained_layout=True, sharey=True)
    for ax, (view, n) in zip(np.atleast_1d(axes), groups, strict=True):
        sel = [r for r in rows if r["view"] == view and r["oversampling"] == n]
        ax.bar(range(len(sel)), [float(r["over_reference"]) for r in sel],
               color=["tab:blue" if r["transfer"] == "gray" else "tab:orange" for r in sel])
        ax.set_xticks(range(len(sel)), [r["variant"] for r in sel], rotation=60, ha="right",
                      fontsize=6)
        ax.axhline(1.0, color="k", lw=0.6)
        ax.set_title(f"{view}, N = {n}", fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("time over the render's own reads")
    fig.savefig(path, dpi=120)


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: (
        p.add_argument("--size", type=int, default=256),
        p.add_argument("--oversamplings", default="2,5"),
        p.add_argument("--repeats", type=int, default=5)))
    oversamplings = [int(n) for n in run.args.oversamplings.split(",")]
    rows = measure(run.args.size, oversamplings, run.args.repeats)
    run.finish(rows, plot=lambda path: plot(rows, path), size=run.args.size,
               resolution=512, views=list(VIEWS))


if __name__ == "__main__":
    main()
