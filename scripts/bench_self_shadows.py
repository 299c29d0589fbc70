"""Self-shadowing of the shaded transfer function: what ``exact`` and ``light_volume`` cost
against ``off`` and how far the light volume lies from ``exact``.

Real CTs through ``load_volume`` (the foot 256^3 and the engine 256^2 x 128, 8-bit, their
``window`` preset), shaded, lacroute N = 2, the CLI's framing and key light (a directional
emitter), ``--resolution`` square, ``--repeats`` interleaved rounds (the first render,
compile and, for ``light_volume``, its build included, apart): each row's time is its
median, its cost the median of its ratios to the same round's ``off`` frame. Errors are the mean
absolute difference of the RGB images against ``exact`` (``light_volume``; ``off``: the
size of the shadow itself), on images in [0, 1]. Two more rows time variants of the light
volume in the same run: ``light_volume_texture`` stores it as the float texture that grids
too large for its face words use, ``light_volume_per_sample`` looks it up at every sample
instead of once a unit step.

Outputs: figures/bench_self_shadows{suffix}.{csv,json,png} (the PNG: the foot off, exact,
light volume).

Usage: python scripts/bench_self_shadows.py [--resolution 256] [--repeats 7] [--suffix _amd]
"""

from __future__ import annotations

import contextlib
import statistics
import time
from unittest import mock

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import cpu, harness
from mi_opacorr.datasets import DATASETS, data_dir
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_self_shadows"
KINDS = ("foot", "engine")
#: ``exact`` last in a round: each row's cost is its median ratio to the round's ``off``
#: frame rendered just before (this shared machine runs in fast and slow phases of
#: seconds, which medians of separate series mix up)
MODES = ("off", "light_volume", "exact")
#: Rows: the modes, and two variants of the light volume timed in the same run: stored as
#: the float texture of the grids too large for its face words (``light_volume_texture``),
#: and looked up at every sample instead of once a unit step (``light_volume_per_sample``).
LEVERS = {"light_volume_texture": ("LIGHT_FACE_WORDS_MAX_BYTES", 0),
          "light_volume_per_sample": ("LOOKUP_ONCE_A_STEP", False)}
ROWS = (*MODES[:2], *LEVERS, MODES[2])
VIEW = "30,20"
#: The goals: the light volume at most this times ``off`` at 256^3, its mean error.
GOALS = {"light_volume_over_off": 1.3, "mean_error": 0.005}


def frame(scene) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    image = mi.render(scene)
    dr.eval(image)
    dr.sync_thread()
    return 1e3 * (time.perf_counter() - start), np.asarray(image)


def lever(row: str):
    """The context a row's frames render in (its variant of the light volume)."""
    from mi_opacorr import self_shadows  # after the harness set the variant
    if row not in LEVERS:
        return contextlib.nullcontext()
    name, value = LEVERS[row]
    return mock.patch.object(self_shadows, name, value)


def timed(row: str, scene) -> tuple[float, np.ndarray]:
    with lever(row):
        return frame(scene)


def measure(kind: str, volume, resolution: int, repeats: int) -> tuple[list, dict]:
    scenes = {mode: mi.load_dict(volume_scene(
        volume, VIEW, (resolution, resolution), transfer="shaded", correction="lacroute",
        oversampling=2, transfer_function="window",
        self_shadows="light_volume" if mode in LEVERS else mode)) for mode in ROWS}
    first = {mode: timed(mode, scene)[0] for mode, scene in scenes.items()}
    times = {mode: [] for mode in ROWS}
    ratios = {mode: [] for mode in ROWS}  # over the same round's off frame
    for _ in range(repeats):
        for mode, scene in scenes.items():
            times[mode].append(timed(mode, scene)[0])
            ratios[mode].append(times[mode][-1] / times["off"][-1])
    images = {mode: timed(mode, scene)[1][..., :3] for mode, scene in scenes.items()}
    rows = []
    for mode in ROWS:
        ms, over_off = statistics.median(times[mode]), statistics.median(ratios[mode])
        rows.append({"kind": kind, "dims": "x".join(map(str, volume.dims)), "mode": mode,
                     "ms": f"{ms:.1f}", "first_ms": f"{first[mode]:.0f}",
                     "over_off": f"{over_off:.3f}",
                     "mean_error_vs_exact": f"{np.abs(images[mode] - images['exact']).mean():.5f}",
                     "max_error_vs_exact": f"{np.abs(images[mode] - images['exact']).max():.4f}",
                     "meets_goals": meets_goals(mode, over_off, images, kind),
                     "cpu": cpu.describe()})
    return rows, images


def meets_goals(mode: str, over_off: float, images: dict, kind: str) -> str:
    """``yes`` / ``no`` for the light volume's row (its cost and its error against the
    goals, both at 256^3 only), empty for the others."""
    if not mode.startswith("light_volume"):
        return ""
    error = np.abs(images[mode] - images["exact"]).mean()
    return "yes" if (over_off <= GOALS["light_volume_over_off"]
                     and error <= GOALS["mean_error"]) else "no"


def plot(images: dict, path) -> None:
    import matplotlib.pyplot as plt
    panels = ("off", "exact", "light_volume")
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4.2))
    for ax, mode in zip(axes, panels, strict=True):
        ax.imshow(np.clip(images[mode], 0.0, 1.0) ** (1 / 2.2))
        ax.set_title(f"self_shadows = {mode}")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--suffix", default="")
    parser.add_argument("--data-dir", default=None)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    folder = data_dir(run.args.data_dir)
    rows, shown = [], None
    for kind in KINDS:
        entry = DATASETS[kind]
        volume = load_volume(folder / entry.path, dims=entry.dims, dtype=entry.dtype,
                             spacing=entry.spacing)
        measured, images = measure(kind, volume, run.args.resolution, run.args.repeats)
        rows += measured
        shown = shown or images
        print(measured, flush=True)
    run.finish(rows, plot=lambda path: plot(shown, path), suffix=run.args.suffix,
               resolution=run.args.resolution, oversampling=2, view=VIEW, goals=GOALS)


if __name__ == "__main__":
    main()
