"""What a frame pays around the march, and why: Dr.Jit kernels that gather and write their
output with its non-temporal stores, against the same kernels writing by a scatter.

Dr.Jit's LLVM backend writes every evaluated output with ``!nontemporal`` stores. On the
Intel Xeon VM this was first measured on, a loop that gathers and then streams its result ran
about 10x slower than one that gathers and scatters (or streams without gathering); on AMD
Zen 3 and Zen 5 the streamed store is the faster (figures/bench_develop.csv). Mitsuba's
``hdrfilm`` develop (two gathers an output value) and ``ImageBlock.put`` (scatter-adds,
atomics) cost milliseconds a 512^2 frame whatever the volume. This script times, warm, medians of
``--repeats`` (kernel execution times from Dr.Jit's kernel history):

- ``kernel``: one float a lane over ``--lanes`` lanes: a load times 2 (no gather), one
  gather then a store, the same gather then a scatter into a fresh array, eight gathers
  then a store;
- ``frame``: a 512^2 film with the opacity AOV: hdrfilm's ``develop()`` against
  :func:`mi_opacorr.wavefront.develop`; ``ImageBlock.put`` (box filter, one sample a
  pixel) against :func:`mi_opacorr.wavefront.splat_each_pixel`; the images compared bit
  for bit;
- ``render``: ``mi.render`` of a nearly empty 8^3 volume at 512^2 (the per-frame overhead)
  with ``ray_order`` tiles and rows.

Outputs: figures/bench_develop.{csv,json,png}.

Usage: python scripts/bench_develop.py [--lanes 1048576] [--repeats 7]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness, wavefront
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import sensor
from mi_opacorr.volumes import write_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_develop"
RESOLUTION = 512
EMPTY_SIZE = 8  # the volume of the per-frame overhead: a few voxels, nearly no march


def timed(make, repeats: int) -> dict:
    """Median wall and summed kernel execution time of evaluating ``make()`` (warm)."""
    walls, kernels = [], []
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        for _ in range(repeats + 1):  # the first compiles
            dr.kernel_history()
            start = time.perf_counter()
            dr.eval(make())
            dr.sync_thread()
            walls.append(time.perf_counter() - start)
            kernels.append(sum(k["execution_time"] for k in dr.kernel_history()
                               if k["type"] == dr.KernelType.JIT))
    return {"wall_ms": f"{1e3 * statistics.median(walls[1:]):.2f}",
            "kernel_ms": f"{statistics.median(kernels[1:]):.2f}"}


def kernel_rows(lanes: int, repeats: int) -> list[dict]:
    index = dr.arange(mi.UInt32, lanes)
    source = dr.arange(mi.Float, lanes)
    dr.eval(index, source)

    def scattered():
        out = dr.zeros(mi.Float, lanes)
        dr.scatter(out, dr.gather(mi.Float, source, index) * 2.0, index)
        return out

    cases = {
        "load, store": lambda: source * 2.0,
        "gather, store": lambda: dr.gather(mi.Float, source, index) * 2.0,
        "gather, scatter": scattered,
        "8 gathers, store": lambda: sum(dr.gather(mi.Float, source, (index + k) % lanes)
                                        for k in range(8)),
    }
    return [{"part": "kernel", "case": name, "lanes": lanes, **timed(make, repeats)}
            for name, make in cases.items()]


def film_parts(repeats: int) -> list[dict]:
    film = mi.load_dict({"type": "hdrfilm", "width": RESOLUTION, "height": RESOLUTION,
                         "rfilter": {"type": "box"}, "pixel_format": "rgb"})
    film.prepare(["opacity"])
    pixel = dr.arange(mi.UInt32, RESOLUTION * RESOLUTION)
    value = mi.Float(pixel) / float(RESOLUTION * RESOLUTION)
    dr.eval(value)
    values = [value, value * 0.5, value * 0.25, mi.Float(1.0), 1.0 - value]
    position = mi.Point2f(mi.Float(pixel % RESOLUTION), mi.Float(pixel // RESOLUTION))

    def put():
        block = film.create_block()
        block.put(position, values)
        return block.tensor().array

    def splat():  # into a cleared film, as each render's prepare() leaves it
        film.clear()
        return wavefront.splat_each_pixel(film, pixel, values).tensor().array

    lanes = RESOLUTION * RESOLUTION
    rows = [{"part": "frame", "case": "ImageBlock.put", "lanes": lanes, **timed(put, repeats)},
            {"part": "frame", "case": "splat_each_pixel", "lanes": lanes,
             **timed(splat, repeats)}]
    same_block = np.array_equal(np.asarray(put()), np.asarray(splat()))
    film.clear()
    block = wavefront.splat_each_pixel(film, pixel, values)
    rows += [{"part": "frame", "case": "hdrfilm develop", "lanes": lanes,
              **timed(film.develop, repeats)},
             {"part": "frame", "case": "wavefront.develop", "lanes": lanes,
              **timed(lambda: wavefront.develop(film, block), repeats)}]
    same_image = np.array_equal(np.asarray(film.develop()),
                                np.asarray(wavefront.develop(film, block)))
    for row in rows:
        row["bit_identical"] = same_block if "put" in row["case"] or "splat" in \
            row["case"] else same_image
    return rows


def render_rows(repeats: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "empty.vol"
        data = np.random.default_rng(0).integers(0, 256, (EMPTY_SIZE,) * 3, dtype=np.uint8)
        write_vol(path, data, uint8=True)
        volume = load_volume(path)
    for order in ("tiles", "rows"):
        scene = mi.load_dict({"type": "scene", "integrator": {
            "type": "opacorr", "volume": volume.plugin_dict(), "correction": "lacroute",
            "ray_order": order},
            "view": sensor(volume, "-z", (RESOLUTION, RESOLUTION))})
        rows.append({"part": "render", "case": f"mi.render {EMPTY_SIZE}^3, {order}",
                     "lanes": RESOLUTION * RESOLUTION,
                     **timed(lambda s=scene: mi.render(s), repeats)})
    return rows


def plot(rows: list[dict], path) -> None:
    fig, ax = plt.subplots(figsize=(8, 3.6), constrained_layout=True)
    y = np.arange(len(rows))
    ax.barh(y, [float(r["kernel_ms"]) for r in rows], color=[
        {"kernel": "C0", "frame": "C1", "render": "C2"}[r["part"]] for r in rows])
    ax.set_yticks(y, [f"{r['part']}: {r['case']}" for r in rows], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("kernel execution time (ms, median)")
    ax.set_title("Gathers next to non-temporal output stores (Dr.Jit LLVM)", fontsize=9)
    fig.savefig(path, dpi=120)


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: (
        p.add_argument("--lanes", type=int, default=1 << 20),
        p.add_argument("--repeats", type=int, default=7)))
    args = run.args
    rows = kernel_rows(args.lanes, args.repeats) + film_parts(args.repeats) + \
        render_rows(args.repeats)
    columns = ("part", "case", "lanes", "wall_ms", "kernel_ms", "bit_identical")
    rows = [{c: row.get(c, "") for c in columns} for row in rows]
    for row in rows:
        print(row, flush=True)
    run.finish(rows, plot=lambda path: plot(rows, path), resolution=RESOLUTION,
               repeats=args.repeats)


if __name__ == "__main__":
    main()
