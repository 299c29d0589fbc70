"""Inverse rendering example: recover a transfer function from renders of three views.

The unknown is the transfer function's control values: the opacities (per unit step) and the
RGB colours at fixed data values, on the 32^3 Marschner–Lobb grid (8-bit values). Targets:
orthographic renders along -z, -x and -y at 64^2 of a known TF (a narrow opacity peak on the
rings' values and a colour ramp), lacroute at N = 4, termination off. The fit starts from a
flat TF (opacity 0.05, gray 0.5 at every control point) and runs Adam (``mi.ad.Adam``) on the
mean squared RGB image error over the three views, keeping every value in [0, 1]. Gradients
come from the integrator's reverse mode with respect to ``integrator.opacity_values`` and
``integrator.color_values``.

Reported: the loss per iteration, and the RMS error of the recovered opacities and colours
against the truth (control values the views barely see, e.g. where no data value falls, are
not determined and keep part of their start).

Outputs: figures/fit_transfer.{png,csv,json}.

Usage: python scripts/fit_transfer.py [--iterations 150] [--resolution 64]
"""

from __future__ import annotations

import time

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.scenes import ensure_marschner_lobb, orthographic_views
from mi_opacorr.transfer import points_text

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "fit_transfer"
GRID = 32
#: Data values of the control points (the unknowns sit at these).
XS = (0.0, 60.0, 100.0, 120.0, 140.0, 180.0, 255.0)
TRUE_OPACITY = (0.0, 0.02, 0.05, 0.6, 0.05, 0.1, 0.3)
TRUE_COLOR = ((0.1, 0.1, 0.6), (0.2, 0.4, 0.8), (0.3, 0.8, 0.6), (0.95, 0.85, 0.3),
              (0.9, 0.4, 0.2), (0.8, 0.2, 0.2), (1.0, 1.0, 1.0))
FLAT_OPACITY = 0.05
FLAT_COLOR = 0.5
LEARNING_RATE = 0.02
CORRECTION, OVERSAMPLING = "lacroute", 4
VIEWS = ((0.0, 0.0, 4.0), (4.0, 0.0, 0.0), (0.0, 4.0, 0.0))
UPS = ((0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0))
KEYS = ("integrator.opacity_values", "integrator.color_values")


def scene_dict(resolution: int, opacity, color) -> dict:
    scene = {"type": "scene", "integrator": {
        "type": "opacorr", "correction": CORRECTION, "oversampling": OVERSAMPLING,
        "termination_threshold": 1.0,
        "opacity_points": points_text(zip(XS, opacity, strict=True)),
        "color_points": points_text((x, *c) for x, c in zip(XS, color, strict=True)),
        "volume": {"type": "gridvolume", "filename": str(ensure_marschner_lobb(GRID)),
                   "to_world": mi.ScalarTransform4f().scale(2.0).translate([-0.5] * 3)}}}
    return {**scene, **orthographic_views(resolution, VIEWS, UPS)}


def renders(scene) -> list[np.ndarray]:
    with dr.suspend_grad():
        return [np.array(mi.render(scene, sensor=v))[..., :3] for v in range(len(VIEWS))]


def fit(resolution: int, iterations: int) -> dict:
    truth = mi.load_dict(scene_dict(resolution, TRUE_OPACITY, TRUE_COLOR))
    targets = [mi.TensorXf(t) for t in renders(truth)]
    flat = ([FLAT_OPACITY] * len(XS), [(FLAT_COLOR,) * 3] * len(XS))
    scene = mi.load_dict(scene_dict(resolution, *flat))
    initial = renders(scene)
    params = mi.traverse(scene)
    optimizer = mi.ad.Adam(lr=LEARNING_RATE)
    for key in KEYS:
        optimizer[key] = params[key]
    params.update(optimizer)
    history = []
    start = time.perf_counter()
    for _ in range(iterations):
        loss = 0.0
        for view, target in enumerate(targets):
            image = mi.render(scene, params, sensor=view)
            loss += dr.mean(dr.square(image[..., :3] - target), axis=None) / len(targets)
        dr.backward(loss)
        history.append(float(np.array(loss).ravel()[0]))
        optimizer.step()
        for key in KEYS:
            optimizer[key] = dr.clip(optimizer[key], 0.0, 1.0)
        params.update(optimizer)
    elapsed = time.perf_counter() - start
    opacity = np.array(params[KEYS[0]])
    color = np.array(params[KEYS[1]]).reshape(-1, 3)
    return {"losses": history, "opacity": opacity, "color": color, "targets": targets,
            "initial": initial, "final": renders(scene),
            "opacity_rms": float(np.sqrt(np.mean((opacity - TRUE_OPACITY) ** 2))),
            "color_rms": float(np.sqrt(np.mean((color - np.array(TRUE_COLOR)) ** 2))),
            "seconds_per_iteration": elapsed / iterations}


def plot(result: dict, path) -> None:
    fig = plt.figure(figsize=(13, 5.2))
    grid = fig.add_gridspec(2, 5, width_ratios=[1, 1, 1, 1.6, 1.6])
    for col, (title, images) in enumerate((("target", result["targets"]),
                                           ("initial (flat TF)", result["initial"]),
                                           ("recovered", result["final"]))):
        for row in range(2):
            ax = fig.add_subplot(grid[row, col])
            ax.imshow(np.clip(np.array(images[row]), 0.0, 1.0) ** (1 / 2.2))  # display sRGB-ish
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{title}, view {'-z' if row == 0 else '-x'}", fontsize=8)
    ax = fig.add_subplot(grid[0, 3])
    ax.plot(XS, TRUE_OPACITY, "k-o", label="true")
    ax.plot(XS, [FLAT_OPACITY] * len(XS), "--", color="gray", label="initial")
    ax.plot(XS, result["opacity"], "C1-o", label="recovered")
    ax.set_xlabel("data value")
    ax.set_ylabel("opacity per unit step")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(grid[1, 3])
    for c, name in enumerate("RGB"):
        ax.plot(XS, np.array(TRUE_COLOR)[:, c], "-o", color=f"C{c}", label=f"true {name}")
        ax.plot(XS, result["color"][:, c], "--x", color=f"C{c}", label=f"recovered {name}")
    ax.set_xlabel("data value")
    ax.set_ylabel("colour")
    ax.legend(fontsize=6, ncol=2)
    ax = fig.add_subplot(grid[:, 4])
    ax.semilogy(result["losses"])
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("image MSE (3 views, RGB)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser) -> None:
    parser.add_argument("--iterations", type=int, default=150)
    parser.add_argument("--resolution", type=int, default=64)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    result = fit(run.args.resolution, run.args.iterations)
    rows = [{"iteration": i, "loss": f"{loss:.6g}"} for i, loss in enumerate(result["losses"])]
    run.finish(rows, plot=lambda path: plot(result, path), grid=GRID, xs=XS,
               true_opacity=TRUE_OPACITY, true_color=TRUE_COLOR,
               recovered_opacity=result["opacity"].round(4).tolist(),
               recovered_color=result["color"].round(4).tolist(),
               initial_loss=result["losses"][0], final_loss=result["losses"][-1],
               opacity_rms=result["opacity_rms"], color_rms=result["color_rms"],
               seconds_per_iteration=result["seconds_per_iteration"],
               learning_rate=LEARNING_RATE, target=f"{CORRECTION} N={OVERSAMPLING}")
    print(f"loss {result['losses'][0]:.4g} -> {result['losses'][-1]:.4g}, opacity RMS "
          f"{result['opacity_rms']:.4f}, colour RMS {result['color_rms']:.4f}")


if __name__ == "__main__":
    main()
