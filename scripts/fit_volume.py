"""Inverse rendering example: recover a Marschner–Lobb volume from three orthographic views.

The unknown is the 24^3 grid itself (13 824 values, data units 0..255). Targets: renders of
the true (unquantized) ML grid along -z, -x and -y at 64^2 with lacroute at N = 16, a
stand-in for the continuous integral of the trilinear reconstruction. Each configuration
(correction mode and N of the integrator being fitted) starts from a constant grid and runs
Adam (``mi.ad.Adam``) on the mean squared image error over the three views (gray transfer
function, termination off), keeping the data in [0, 255] after each step. Gradients come from
the integrator's reverse mode (``dr.backward`` through ``mi.render``).

Reported per configuration: the loss curve, the final image error, and the RMS error of the
recovered grid against the truth (in data units; the views are only three projections, so the
grid is not determined by them and this error stays well above zero).

Outputs: figures/fit_volume.{png,csv,json}.

Usage: python scripts/fit_volume.py [--iterations 200] [--grid 24] [--resolution 64]
"""

from __future__ import annotations

import time

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.plots import Panel, show
from mi_opacorr.scenes import generated_dir, orthographic_views
from mi_opacorr.volumes import marschner_lobb_grid, write_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "fit_volume"
#: (correction, N) of the integrator being fitted.
CONFIGS = (("none", 1), ("none", 4), ("lacroute", 4), ("newman", 4), ("exact", 4))
TARGET = ("lacroute", 16)
INITIAL_VALUE = 64.0
LEARNING_RATE = 5.0
#: Views along -z, -x and -y (camera positions; all look at the origin).
VIEWS = ((0.0, 0.0, 4.0), (4.0, 0.0, 0.0), (0.0, 4.0, 0.0))
UPS = ((0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0))


def scene_dict(path: str, resolution: int, correction: str, n: int) -> dict:

    scene = {"type": "scene", "integrator": {
        "type": "opacorr", "correction": correction, "oversampling": n, "max_value": 255.0,
        "termination_threshold": 1.0,
        "volume": {"type": "gridvolume", "filename": path,
                   "to_world": mi.ScalarTransform4f().scale(2.0).translate([-0.5] * 3)}}}
    return {**scene, **orthographic_views(resolution, VIEWS, UPS)}


def fit(truth_path: str, initial_path: str, resolution: int, iterations: int,
        correction: str, n: int, targets: list, truth: np.ndarray) -> dict:

    scene = mi.load_dict(scene_dict(initial_path, resolution, correction, n))
    params = mi.traverse(scene)
    key = "integrator.volume.data"
    optimizer = mi.ad.Adam(lr=LEARNING_RATE)
    optimizer[key] = params[key]
    params.update(optimizer)
    losses = []
    start = time.perf_counter()
    for _ in range(iterations):
        loss = 0.0
        for view, target in enumerate(targets):
            image = mi.render(scene, params, sensor=view)
            loss += dr.mean(dr.square(image[..., 0] - target), axis=None) / len(targets)
        dr.backward(loss)
        losses.append(float(np.array(loss).ravel()[0]))
        optimizer.step()
        optimizer[key] = dr.clip(optimizer[key], 0.0, 255.0)
        params.update(optimizer)
    elapsed = time.perf_counter() - start
    with dr.suspend_grad():
        images = [np.array(mi.render(scene, sensor=v))[..., 0] for v in range(len(targets))]
    final = float(np.mean([np.mean((im - t) ** 2) for im, t in zip(images, targets,
                                                                    strict=True)]))
    recovered = np.array(params[key])[..., 0]
    return {"losses": losses, "final_loss": final, "images": images, "recovered": recovered,
            "volume_rms": float(np.sqrt(np.mean((recovered - truth) ** 2))),
            "seconds_per_iteration": elapsed / iterations}


def plot(results: dict, targets: list, initial_images: list, path) -> None:


    columns = 2 + len(results)
    fig = plt.figure(figsize=(2.2 * columns + 4.5, 4.8))
    grid = fig.add_gridspec(2, columns + 1, width_ratios=[1] * columns + [2.2])
    shown = [("target (lacroute N=16)", targets), ("initial", initial_images)] + [
        (f"fitted with {c} N={n}\nimage MSE {r['losses'][-1]:.1e}", r["images"])
        for (c, n), r in results.items()]
    for col, (title, images) in enumerate(shown):
        for row in range(2):  # views along -z and -x
            ax = fig.add_subplot(grid[row, col])
            show(ax, Panel(images[row], title if row == 0 else ("view along -x" if col == 0
                                                                   else "")))
    ax = fig.add_subplot(grid[:, columns])
    for (c, n), r in results.items():
        ax.semilogy(r["losses"], label=f"{c} N={n}")
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("image MSE (3 views)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser) -> None:
    parser.add_argument("--iterations", type=int, default=200)
    parser.add_argument("--grid", type=int, default=24)
    parser.add_argument("--resolution", type=int, default=64)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    truth = marschner_lobb_grid(args.grid, quantize=False)
    truth_path = write_vol(generated_dir() / f"fit_truth_{args.grid}.vol", truth)
    initial_path = write_vol(generated_dir() / f"fit_initial_{args.grid}.vol",
                             np.full_like(truth, INITIAL_VALUE))
    with dr.suspend_grad():
        target_scene = mi.load_dict(scene_dict(str(truth_path), args.resolution, *TARGET))
        targets = [mi.TensorXf(np.array(mi.render(target_scene, sensor=v))[..., 0])
                   for v in range(len(VIEWS))]
        initial_scene = mi.load_dict(scene_dict(str(initial_path), args.resolution,
                                                "lacroute", 1))
        initial_images = [np.array(mi.render(initial_scene, sensor=v))[..., 0]
                          for v in range(len(VIEWS))]
    results, rows = {}, []
    for correction, n in CONFIGS:
        r = fit(str(truth_path), str(initial_path), args.resolution, args.iterations,
                correction, n, targets, truth)
        results[correction, n] = r
        rows.append({"correction": correction, "oversampling": n,
                     "initial_loss": f"{r['losses'][0]:.6g}",
                     "final_loss": f"{r['final_loss']:.6g}",
                     "volume_rms": f"{r['volume_rms']:.3f}",
                     "initial_volume_rms": f"{np.sqrt(np.mean((INITIAL_VALUE - truth) ** 2)):.3f}",
                     "seconds_per_iteration": f"{r['seconds_per_iteration']:.3f}"})
        print(rows[-1], flush=True)
    images = [np.array(t) for t in targets]
    run.finish(rows, plot=lambda path: plot(results, images, initial_images, path),
               grid=args.grid, resolution=args.resolution, iterations=args.iterations,
                  target=f"{TARGET[0]} N={TARGET[1]}", learning_rate=LEARNING_RATE,
                  initial_value=INITIAL_VALUE,
                  loss_curves={f"{c} N={n}": r["losses"] for (c, n), r in results.items()})


if __name__ == "__main__":
    main()
