"""Can a per-voxel correction converge like Lacroute's at a lower cost?

For N in {2, 3, 5, 8, 10, 16}, every candidate's mean absolute error and warm render time as
ratios to ``lacroute`` (the acceptance asks for an error within 5% of lacroute's and a time
below it at every N), on Marschner-Lobb (against the analytic gold standard) and on two CT
volumes (engine, foot; against lacroute N = 64, sample_offset 0, as in error_vs_time.py) plus
engine at 128^2 against a float64 continuous reference (the numpy twin, lacroute N = 16, 32,
64, extrapolated with the measured convergence order), so the CT verdict does not rest on a
float32 lacroute reference.

Candidates (the ones not built in are defined here and registered with
``mi_opacorr.register_correction``; all keep the per-voxel structure):

* ``newman``, ``geometric`` (built in): one scale ``p`` per voxel on the raw opacities.
* ``extinction_scaled``: one ``p`` on the extinctions ``-ln(1 - a_i)`` (the first-order
  weights of the continuous limit), the voxel transparency fixed to Lacroute's by the last
  sample.
* ``taylor_scaled``: one ``p`` on ``w(x_i) = 1 - 1 / T_6(x_i)``, ``x_i = -ln(1 - a_i) / N``
  (``T_6`` the Taylor polynomial of ``e^x``): a lower bound of Lacroute's own per-sample opacity
  ``1 - e^{-x}`` with relative error ``x^6 / 5040``; transparency fixed by the last sample.
* ``taylor_split``: the same weights unscaled (no root at all), the last sample fixing the
  voxel transparency to Lacroute's exactly (``w <= 1 - e^{-x}`` keeps it feasible).
* ``taylor_split_fast``: the same with ``log2(1 - a)`` by mi_opacorr.fastmath's polynomial.
* ``lacroute_precise``: Lacroute with Dr.Jit's ``log``/``exp`` (the built-in ``lacroute``
  uses fastmath's polynomials on LLVM): what the polynomial evaluation itself buys.

Outputs: figures/per_voxel_study.{png,csv,json}. Usage:
python scripts/per_voxel_study.py [--repeats 5] [--resolution 256] [--no-float64] [--plot-only]
"""

from __future__ import annotations

import csv
import math
import tempfile
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np
from matplotlib.ticker import LogFormatter

from mi_opacorr import corrections, fastmath, harness
from mi_opacorr import twin as reference
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.grid import volume_to_local
from mi_opacorr.scenes import camera_rays, ensure_marschner_lobb, scene_path
from mi_opacorr.sweep import read_metrics, run

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "per_voxel_study"
OVERSAMPLINGS = (2, 3, 5, 8, 10, 16)
#: The built-in corrections compared (exact is newman's root made exact: left out, slow).
BUILT_IN = tuple(m for m in CORRECTIONS if m != "exact")
CANDIDATES = ("extinction_scaled", "taylor_scaled", "taylor_split", "taylor_split_fast",
              "lacroute_precise")
REFERENCE_N = 64
#: Acceptance: error within 5% of lacroute's, time below lacroute's.
ERROR_RATIO_MAX = 1.05
TIME_RATIO_MAX = 1.0
#: The float64 continuous reference: numpy twin at these N, extrapolated (order measured).
FLOAT64_NS = (16, 32, 64)
FLOAT64_RESOLUTION = 128
#: Coefficients 1/(k+1)!, k = 0..5, of (T_6(x) - 1) / x.
TAYLOR_TERMS = tuple(1.0 / math.factorial(k + 1) for k in range(6))


# ------------------------------------------------------------------ the candidate corrections

def taylor_opacity(x):
    """``1 - 1 / T_6(x)``: below ``1 - e^{-x}`` (``T_6(x) <= e^x``), increasing, 1 at inf."""

    t = TAYLOR_TERMS[-1]
    for c in reversed(TAYLOR_TERMS[:-1]):
        t = dr.fma(t, x, c)
    tail = x * t  # T_6(x) - 1
    return tail / (1.0 + tail)


def _extinctions(alphas, fast: bool = False):
    """``-ln(1 - a)`` per sample (opacities clamped below 1 so that it stays finite)."""


    out = []
    for a in alphas:
        a = dr.minimum(a, corrections.EXACT_START_MAX)
        if fast and fastmath.uses_polynomials(a):
            out.append(fastmath.log2_transparency(a) * -math.log(2.0))
        else:
            out.append(-corrections.log1p(-a))
    return out


def _fix_last(first, last_weight, target_m1):
    """The first N - 1 corrected opacities, then the last one that makes the voxel's
    transparency equal its target ``T_v`` (given as ``T_v - 1``)."""


    Q, Q_m1, _ = corrections.transparency_terms(first, 1.0)
    excess = dr.select(Q < corrections.DIRECT_FORM_BELOW, Q - (target_m1 + 1.0), Q_m1 - target_m1)
    last = excess / dr.select(Q > 0.0, Q, 1.0)
    return list(first) + [dr.select(Q <= 0.0, last_weight, dr.clip(last, 0.0, 1.0))]


def _scaled(weights, alphas):
    """One ``p`` per voxel on ``weights`` (geometric's tangent start and Newton step) for
    Lacroute's voxel transparency, fixed exactly by the last sample."""


    opaque, _, target_m1, root_m1 = corrections._geometric_target(alphas)
    total = weights[0]
    for w in weights[1:]:
        total = total + w
    p = corrections._geometric_scale(weights, (opaque, total, target_m1, root_m1),
                           corrections.GEOMETRIC_ITERATIONS)
    p = dr.select(total <= 0.0, 0.0, p)
    return _fix_last([p * w for w in weights[:-1]], p * weights[-1], target_m1)


def extinction_scaled(alphas):

    if len(alphas) == 1:
        return alphas
    extinctions = _extinctions(alphas)
    # p must keep every p w_i <= 1; scaling the weights to a maximum of 1 lets p live in [0, 1]
    largest = extinctions[0]
    for x in extinctions[1:]:
        largest = dr.maximum(largest, x)
    inv = 1.0 / dr.select(largest > 0.0, largest, 1.0)
    return _scaled([x * inv for x in extinctions], alphas)


def taylor_scaled(alphas):
    n = len(alphas)
    if n == 1:
        return alphas
    return _scaled([taylor_opacity(x * (1.0 / n)) for x in _extinctions(alphas)], alphas)


def _taylor_split(alphas, fast: bool):

    n = len(alphas)
    if n == 1:
        return alphas
    weights = [taylor_opacity(x * (1.0 / n)) for x in _extinctions(alphas[:-1], fast)]
    return _fix_last(weights, 1.0, corrections._geometric_target(alphas)[2])


def taylor_split(alphas):
    return _taylor_split(alphas, fast=False)


def taylor_split_fast(alphas):
    return _taylor_split(alphas, fast=True)


def register_candidates() -> None:

    functions = {"extinction_scaled": extinction_scaled, "taylor_scaled": taylor_scaled,
                 "taylor_split": taylor_split, "taylor_split_fast": taylor_split_fast,
                 "lacroute_precise": corrections.correct_lacroute_precise}
    for name in CANDIDATES:
        corrections.register_correction(name, functions[name])


# ------------------------------------------------------------------ measurement

def float64_reference(resolution: int):
    """Engine's continuous limit (sample_offset 0) from the numpy twin: lacroute at
    FLOAT64_NS, extrapolated with the convergence order measured from the three."""


    scene = mi.load_file(str(scene_path("engine")), resolution=str(resolution),
                         correction="lacroute", oversampling="1", termination_threshold="1",
                         sample_offset="0")
    integrator = scene.integrator()
    data = np.asarray(mi.traverse(integrator.volume)["data"], np.float64)[..., 0]
    origins, directions, shape = camera_rays(scene)
    grid = reference.Grid(data, volume_to_local(integrator.volume))
    images = [reference.render_rays(grid, origins, directions, unit_step=integrator.unit_step,
                            max_value=integrator.max_value, correction="lacroute",
                            oversampling=n, sample_offset=0.0)[0].reshape(shape)
              for n in FLOAT64_NS]
    ratio = np.abs(images[1] - images[0]).mean() / np.abs(images[2] - images[1]).mean()
    limit = images[2] + (images[2] - images[1]) / (ratio - 1.0)
    return limit, {"float64_ns": list(FLOAT64_NS), "error_ratio_per_halving": float(ratio),
                   "order": float(math.log2(ratio)),
                   "estimated_error_of_N64": float(np.abs(limit - images[2]).mean())}


def panel(label: str, scene_name: str, resolution: int, offset: float, reference, repeats: int,
          out: Path) -> list[dict]:
    """One sweep per N (every mode side by side, interleaved timing)."""

    rows = []
    for n in OVERSAMPLINGS:
        spec = {"sweep": {"name": f"{label}_{n}".replace(" ", "_"),
                          "scenes": [str(scene_path(scene_name))], "reference": reference,
                          "timing": "interleaved", "repeats": repeats},
                "fixed": {"resolution": resolution, "termination_threshold": 1,
                          "sample_offset": offset, "oversampling": n},
                "parameters": {"correction": [*BUILT_IN, *CANDIDATES]}}
        metrics = {r["correction"]: r for r in read_metrics(run(spec, out=out, log=print))}
        lacroute = metrics["lacroute"]
        for mode, r in metrics.items():
            error, seconds = float(r["mean_abs_error"]), float(r["time_s"])
            rows.append({"panel": label, "mode": mode, "oversampling": n,
                         "mean_abs_error": error, "median_s": seconds,
                         "compile_s": float(r["compile_s"]),
                         "error_ratio": error / float(lacroute["mean_abs_error"]),
                         "time_ratio": seconds / float(lacroute["time_s"])})
    return rows


def verdicts(rows: list[dict]) -> dict:
    """Per panel and candidate: does it meet the acceptance at every N?"""
    out: dict = {}
    for r in rows:
        if r["mode"] in ("lacroute", "none"):
            continue
        entry = out.setdefault(r["panel"], {}).setdefault(
            r["mode"], {"error_ok": True, "time_ok": True, "worst_error_ratio": 0.0,
                        "worst_time_ratio": 0.0})
        entry["error_ok"] &= r["error_ratio"] <= ERROR_RATIO_MAX
        entry["time_ok"] &= r["time_ratio"] < TIME_RATIO_MAX
        entry["worst_error_ratio"] = max(entry["worst_error_ratio"], r["error_ratio"])
        entry["worst_time_ratio"] = max(entry["worst_time_ratio"], r["time_ratio"])
    return out


def plot(rows: list[dict], path) -> None:


    panels = list(dict.fromkeys(r["panel"] for r in rows))
    modes = [m for m in (*BUILT_IN, *CANDIDATES) if m not in ("none", "lacroute")]
    fig, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 7),
                             constrained_layout=True, squeeze=False)
    for col, label in enumerate(panels):
        sub = [r for r in rows if r["panel"] == label]
        for k, mode in enumerate(modes):
            pts = sorted((r for r in sub if r["mode"] == mode), key=lambda r: r["oversampling"])
            style = dict(marker="os^vDPX"[k % 7], color=f"C{k}", label=mode, ms=4)
            axes[0, col].semilogy([r["oversampling"] for r in pts],
                                  [r["error_ratio"] for r in pts], **style)
            axes[1, col].plot([r["oversampling"] for r in pts],
                              [r["time_ratio"] for r in pts], **style)
        axes[0, col].axhline(ERROR_RATIO_MAX, color="k", ls="--", lw=0.8)
        axes[0, col].yaxis.set_major_formatter(LogFormatter(labelOnlyBase=False))
        axes[0, col].yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False,
                                                            minor_thresholds=(2, 0.5)))
        axes[1, col].axhline(TIME_RATIO_MAX, color="k", ls="--", lw=0.8)
        axes[0, col].set_title(label, fontsize=9)
        axes[0, col].set_ylabel("mean |error| / lacroute's")
        axes[1, col].set_ylabel("render time / lacroute's")
        axes[1, col].set_xlabel("N (samples per voxel)")
    axes[0, 0].legend(fontsize=7)
    fig.savefig(path, dpi=120)


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-float64", action="store_true",
                        help="skip the panel against the float64 continuous reference")
    parser.add_argument("--plot-only", action="store_true",
                        help="redraw the figure from figures/per_voxel_study.csv")


def main() -> None:
    run_ = harness.start(NAME, __doc__, configure)
    args = run_.args
    if args.plot_only:
        with open(run_.path()) as f:
            rows = [{k: (v if k in ("panel", "mode") else float(v)) for k, v in r.items()}
                    for r in csv.DictReader(f)]
        plot(rows, run_.path(ext="png"))
        return
    register_candidates()
    ensure_marschner_lobb()
    lacroute_64 = {"correction": "lacroute", "oversampling": REFERENCE_N, "sample_offset": 0.0}
    info = {}
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch)
        rows = panel("ML vs gold", "marschner_lobb", args.resolution, 0.5, "gold",
                     args.repeats, out)
        for ct in ("engine", "foot"):
            rows += panel(f"{ct} vs lacroute N={REFERENCE_N}", ct, args.resolution, 0.0,
                          lacroute_64, args.repeats, out)
        if not args.no_float64:
            limit, info = float64_reference(FLOAT64_RESOLUTION)
            rows += panel(f"engine {FLOAT64_RESOLUTION}px vs float64 limit", "engine",
                          FLOAT64_RESOLUTION, 0.0, limit, args.repeats, out)
    table = [{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()}
             for r in rows]
    result = verdicts(rows)
    run_.finish(table, plot=lambda path: plot(rows, path), resolution=args.resolution,
                repeats=args.repeats, acceptance={"error_ratio_max": ERROR_RATIO_MAX,
                              "time_ratio_below": TIME_RATIO_MAX},
                verdicts=result, float64_reference=info)
    for label, modes in result.items():
        for mode, v in modes.items():
            print(f"{label:34s} {mode:18s} error<=5%: {v['error_ok']!s:5s} (worst "
                  f"{v['worst_error_ratio']:.3f})  faster: {v['time_ok']!s:5s} (worst "
                  f"{v['worst_time_ratio']:.3f})")


if __name__ == "__main__":
    main()
