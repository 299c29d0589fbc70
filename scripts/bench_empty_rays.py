"""Per-ray overhead: what a frame costs where the rays sample nothing.

A user's CT is mostly air around the object, and a ray through air adds nothing to the image.
This script times 512^2 frames (N = 2, lacroute, gray, termination off, warm medians of
``--repeats``, interleaved) of volumes through ``load_volume``, each with empty-space
skipping on (the default: rays clipped to the box of the macro cells that are not empty,
steps over cubes of empty cells) and off (every ray marched through the whole box):

- ``empty``: an all-zero 256^3 volume (nothing visible: no ray marches);
- ``dense``: 256^3 8-bit noise (every cell visible: the clip and the cubes cannot help);
- ``island``: 256^3 of air around a 64^3 noise block (the clip and the cubes at work);
- ``foot``: the foot CT (256^3, 69 % zero voxels), Eq 7's ramp and the ``window`` preset.

``empty_over_dense`` is the goal's ratio (an empty frame at most 0.15 of a dense one); the
images with skipping on and off are compared (``max_abs_difference``: 0 where lossless).

Outputs: figures/bench_empty_rays{suffix}.{csv,json}.

Usage: python scripts/bench_empty_rays.py [--repeats 5] [--suffix _amd]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import cpu, harness
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_empty_rays"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
FOOT = DATA / "foot" / "foot_256x256x256_uint8_zfplossy.raw"
SIZE = 256
RESOLUTION = (512, 512)
#: Eq 7's ramp thinned so no ray saturates (termination is off anyway): M = 255 / 0.02.
THIN_MAX_VALUE = 255.0 / 0.02
#: The per-ray overhead goal: an empty frame at most this share of a dense one.
GOALS = {"empty_over_dense": 0.15}


def volumes(folder: Path) -> dict:
    rng = np.random.default_rng(35)
    empty = np.zeros((SIZE,) * 3, np.uint8)
    dense = rng.integers(0, 256, (SIZE,) * 3, dtype=np.uint8)
    island = np.zeros((SIZE,) * 3, np.uint8)
    island[96:160, 80:144, 120:184] = dense[:64, :64, :64]
    out = {}
    for name, data in (("empty", empty), ("dense", dense), ("island", island)):
        path = folder / f"{name}.raw"
        data.tofile(path)
        out[name] = load_volume(path, dims=(SIZE,) * 3, dtype="uint8")
    if FOOT.exists():
        out["foot"] = load_volume(FOOT, dims=(SIZE,) * 3, dtype="uint8")
    return out


def frame(scene) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    image = mi.render(scene)
    dr.eval(image)
    dr.sync_thread()
    return 1e3 * (time.perf_counter() - start), image


def measure(name: str, volume, view: str, tf: dict, repeats: int) -> dict:
    scenes = {on: mi.load_dict(volume_scene(
        volume, view, RESOLUTION, correction="lacroute", oversampling=2,
        termination_threshold=1.0, empty_space_skipping=on, **tf)) for on in (True, False)}
    first = {on: frame(s)[0] for on, s in scenes.items()}
    times = {on: [] for on in scenes}
    for _ in range(repeats):
        for on, scene in scenes.items():
            times[on].append(frame(scene)[0])
    images = {on: np.asarray(frame(s)[1]) for on, s in scenes.items()}
    plan = scenes[True].integrator()._plan
    on, off = statistics.median(times[True]), statistics.median(times[False])
    return {"volume": name, "view": view, "tf": tf.get("transfer_function", "eq7"),
            "on_ms": f"{on:.1f}", "off_ms": f"{off:.1f}", "on_over_off": f"{on / off:.3f}",
            "first_on_ms": f"{first[True]:.0f}", "first_off_ms": f"{first[False]:.0f}",
            "clipped": plan.visible is not None, "skips": plan.skip is not None,
            "empty_cells": "" if plan.skip is None else f"{plan.skip.fraction:.3f}",
            "max_abs_difference": f"{np.abs(images[True] - images[False]).max():.1e}",
            "cpu": cpu.describe()}


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--views", default="-z,30,20")
    parser.add_argument("--suffix", default="")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    views = ["-z", "30,20"] if run.args.views == "-z,30,20" else run.args.views.split(";")
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for name, volume in volumes(Path(folder)).items():
            tfs = [{"max_value": THIN_MAX_VALUE}]
            if name == "foot":
                tfs.append({"transfer_function": "window"})
            for tf in tfs:
                for view in views:
                    rows.append(measure(name, volume, view, tf, run.args.repeats))
                    print(rows[-1], flush=True)
    for row in rows:  # the goal's ratio: the empty frame over the dense one, same view
        if row["volume"] == "empty":
            dense = next(r for r in rows if r["volume"] == "dense" and r["view"] == row["view"])
            row["empty_over_dense"] = f"{float(row['on_ms']) / float(dense['on_ms']):.3f}"
    columns = list(dict.fromkeys(k for row in rows for k in row))
    run.finish([{k: row.get(k, "") for k in columns} for row in rows], suffix=run.args.suffix,
               resolution=list(RESOLUTION), size=SIZE, oversampling=2, goals=GOALS)


if __name__ == "__main__":
    main()
