"""Self-shadowing of the shaded transfer function: what ``exact`` and ``light_volume`` cost
against ``off`` and how far the light volume lies from ``exact``.

Real CTs through ``load_volume`` (the foot 256^3 and the engine 256^2 x 128, 8-bit, their
``window`` preset), shaded, lacroute N = 2, the CLI's framing and key light (a directional
emitter), ``--resolution`` square, warm medians of ``--repeats`` interleaved (the first
render, compile and, for ``light_volume``, its build included, apart). Errors are the mean
absolute difference of the RGB images against ``exact`` (``light_volume``; ``off``: the
size of the shadow itself), on images in [0, 1]. A fourth row, ``light_volume_texture``,
stores the light volume as the float texture that grids too large for its face words use,
timed in the same run.

Outputs: figures/bench_self_shadows{suffix}.{csv,json,png} (the PNG: the foot off, exact,
light volume).

Usage: python scripts/bench_self_shadows.py [--resolution 256] [--repeats 7] [--suffix _amd]
"""

from __future__ import annotations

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
MODES = ("off", "exact", "light_volume")
#: Rows: the modes, and the light volume stored as the float texture of the grids too large
#: for its face words (``light_volume_texture``, built so for the comparison).
ROWS = (*MODES, "light_volume_texture")
VIEW = "30,20"
#: The issue's goals: the light volume at most this times ``off`` at 256^3, its mean error.
GOALS = {"light_volume_over_off": 1.3, "mean_error": 0.005}


def frame(scene) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    image = mi.render(scene)
    dr.eval(image)
    dr.sync_thread()
    return 1e3 * (time.perf_counter() - start), np.asarray(image)


def first_frames(scenes: dict) -> dict:
    """Each scene's first render in ms (``light_volume_texture``: its light volume built as
    the float texture)."""
    from mi_opacorr import self_shadows  # after the harness set the variant

    first = {}
    for mode, scene in scenes.items():
        texture = mode == "light_volume_texture"
        with mock.patch.object(self_shadows, "LIGHT_FACE_WORDS_MAX_BYTES",
                               0 if texture else self_shadows.LIGHT_FACE_WORDS_MAX_BYTES):
            first[mode] = frame(scene)[0]
    return first


def measure(kind: str, volume, resolution: int, repeats: int) -> tuple[list, dict]:
    scenes = {mode: mi.load_dict(volume_scene(
        volume, VIEW, (resolution, resolution), transfer="shaded", correction="lacroute",
        oversampling=2, transfer_function="window",
        self_shadows=mode.removesuffix("_texture"))) for mode in ROWS}
    first = first_frames(scenes)
    times = {mode: [] for mode in ROWS}
    for _ in range(repeats):
        for mode, scene in scenes.items():
            times[mode].append(frame(scene)[0])
    images = {mode: frame(scene)[1][..., :3] for mode, scene in scenes.items()}
    off = statistics.median(times["off"])
    rows = []
    for mode in ROWS:
        ms = statistics.median(times[mode])
        rows.append({"kind": kind, "dims": "x".join(map(str, volume.dims)), "mode": mode,
                     "ms": f"{ms:.1f}", "first_ms": f"{first[mode]:.0f}",
                     "over_off": f"{ms / off:.3f}",
                     "mean_error_vs_exact": f"{np.abs(images[mode] - images['exact']).mean():.5f}",
                     "max_error_vs_exact": f"{np.abs(images[mode] - images['exact']).max():.4f}",
                     "meets_goals": meets_goals(mode, ms / off, images, kind),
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
    fig, axes = plt.subplots(1, len(MODES), figsize=(4 * len(MODES), 4.2))
    for ax, mode in zip(axes, MODES, strict=True):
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
