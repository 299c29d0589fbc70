"""Wood-grain banding at the unit step, and jittered ray starts averaging it out.

The CT scenes (foot and lobster: orthographic views along a grid axis; engine: oblique),
gray transfer function, lacroute at N = 1: the fixed sample positions of neighbouring rays
cross the voxel planes in step, which shows as bands (slices). Jittered starts
(``jitter = true``) move each ray's samples by a fraction of the step drawn from the
sampler, trading bands for noise that more samples per pixel average out. The scenes use a
stratified, non-jittered sampler: at 1 spp its draw is the stratum midpoint 1/2 (jitter
changes nothing), at K spp the K draws of a pixel are the K stratum midpoints. At 1, 4 and
16 spp, fixed and jittered starts are compared with lacroute at N = 32 with
``sample_offset = 0`` (its samples tile the box: the continuous integral of the
reconstruction, which jittered starts estimate without bias per unit step) rendered at the
same spp (same pixel footprint). Per render: the mean absolute error; its structured part
(mean |error| after a 5 x 5 box blur: bands survive the blur, per-pixel noise mostly does
not); and its high-pass part (RMS of the error minus that blur: the bands' fine structure).

Outputs: figures/jitter_banding.{png,csv,json} (panels: fixed 1 spp | fixed 16 spp | jitter
16 spp | reference 16 spp, below them their errors x30; right: the statistics against spp).

Usage: python scripts/jitter_banding.py [--resolution 256] [--scenes foot,lobster,engine]
       [--figure foot]
"""

from __future__ import annotations

import time

import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.plots import Panel, show
from mi_opacorr.scenes import ensure_generated, scene_path

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "jitter_banding"
REFERENCE_N = 32
BLUR = 5
SPPS = (1, 4, 16)


def box_blur(image: np.ndarray, size: int) -> np.ndarray:
    """Mean over size x size windows ('valid' part)."""
    c = np.cumsum(np.cumsum(np.pad(image, ((1, 0), (1, 0))), axis=0), axis=1)
    return (c[size:, size:] - c[:-size, size:] - c[size:, :-size] + c[:-size, :-size]) / size**2


def compute(scene_name: str, resolution: int) -> tuple[list[dict], dict]:
    ensure_generated(scene_name)  # the scene file's volume, made on a new machine
    path = str(scene_path(scene_name))
    rows, images = [], {}
    for spp in SPPS:
        # the reference sees the same pixel footprint (spp positions per pixel)
        reference = np.array(mi.render(mi.load_file(path, resolution=resolution,
                                                    correction="lacroute",
                                                    oversampling=REFERENCE_N,
                                                    sample_offset=0.0), spp=spp))[..., 0]
        images[f"reference_{spp}spp"] = reference
        for jitter in (False, True):
            label = f"{'jitter' if jitter else 'fixed'}_{spp}spp"
            scene = mi.load_file(path, resolution=resolution, correction="lacroute",
                                 oversampling=1, jitter=jitter)
            mi.render(scene, spp=spp)  # compile
            start = time.perf_counter()
            image = np.array(mi.render(scene, spp=spp))[..., 0]
            elapsed = time.perf_counter() - start
            error = image - reference
            images[label] = image
            margin = BLUR // 2
            high_pass = error[margin:-margin, margin:-margin] - box_blur(error, BLUR)
            rows.append({"scene": scene_name, "config": label, "oversampling": 1,
                         "jitter": jitter, "spp": spp,
                         "mean_abs_error": f"{np.abs(error).mean():.6f}",
                         "structured_error": f"{np.abs(box_blur(error, BLUR)).mean():.6f}",
                         "high_pass_rms": f"{np.sqrt(np.mean(high_pass**2)):.6f}",
                         "render_time_s": f"{elapsed:.4f}"})
            print(rows[-1], flush=True)
    return rows, images


#: Figure columns, and the reference each one's error is taken against (same spp).
SHOWN = ("fixed_1spp", "fixed_16spp", "jitter_16spp", "reference_16spp")
SHOWN_REFERENCE = ("reference_1spp", "reference_16spp", "reference_16spp", "reference_16spp")


def plot(rows: list[dict], images: dict, figure_scene: str, path) -> None:
    """Top: the figure scene's renders; bottom: their |error| on one colour scale; right: the
    high-pass error (the bands) against spp, fixed vs jittered, for every scene."""


    fig = plt.figure(figsize=(15, 6.4))
    grid = fig.add_gridspec(2, 6, width_ratios=[1, 1, 1, 1, 0.15, 1.6])
    errors = {key: np.abs(images[key] - images[ref])
              for key, ref in zip(SHOWN, SHOWN_REFERENCE, strict=True)}
    scale = max(float(e.max()) for key, e in errors.items() if key != "reference_16spp")
    for col, key in enumerate(SHOWN):
        error = errors[key]
        ax = fig.add_subplot(grid[0, col])
        show(ax, Panel(images[key], f"{key.replace('_', ', ')}\nmean |err| {error.mean():.5f}"
                       if key != "reference_16spp" else "reference, 16 spp"))
        ax = fig.add_subplot(grid[1, col])
        artist = show(ax, Panel(error, "|error|" if key != "reference_16spp"
                                else "(reference)", error=True), scale)
    fig.colorbar(artist, ax=fig.axes[-1], fraction=0.05, label="|intensity - reference|")
    for row, (metric, label) in enumerate((("high_pass_rms", "high-pass RMS of error"),
                                           ("mean_abs_error", "mean |error|"))):
        ax = fig.add_subplot(grid[row, 5])
        for k, scene in enumerate(dict.fromkeys(r["scene"] for r in rows)):
            for jitter, style in ((False, "--"), (True, "-")):
                pts = [(r["spp"], float(r[metric])) for r in rows
                       if r["scene"] == scene and r["jitter"] is jitter]
                ax.loglog(*zip(*pts, strict=True), style, marker="o", color=f"C{k}",
                          label=f"{scene}, {'jitter' if jitter else 'fixed'}")
        ax.set_xticks(SPPS, [str(s) for s in SPPS])
        ax.set_xlabel("samples per pixel")
        ax.set_ylabel(label)
        if row == 0:
            ax.legend(fontsize=7)
    fig.suptitle(f"{figure_scene}: lacroute N = 1, fixed vs jittered starts, against "
                 f"lacroute N = {REFERENCE_N} (offset 0, same spp)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--scenes", default="foot,lobster,engine")
    parser.add_argument("--figure", default="foot", help="scene shown in the figure")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    rows, images = [], {}
    for name in args.scenes.split(","):
        scene_rows, scene_images = compute(name, args.resolution)
        rows += scene_rows
        if name == args.figure:
            images = scene_images
    run.finish(rows, plot=lambda path: plot(rows, images, args.figure, path),
               resolution=args.resolution, figure_scene=args.figure,
                  reference=f"lacroute N={REFERENCE_N}, sample_offset 0, same spp",
                  structured_error=f"mean |{BLUR}x{BLUR} box blur of the error|",
                  high_pass_rms=f"RMS of the error minus its {BLUR}x{BLUR} box blur",
                  panels=" | ".join(SHOWN))


if __name__ == "__main__":
    main()
