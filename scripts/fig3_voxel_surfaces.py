"""Lee & Newman, Fig. 3: a 2x oversampled voxel over all pairs of 8-bit sample values.

For N = 2 and every pair (v_1, v_2) of 8-bit values (gray transfer function: a = C = v/255,
v_1 the unit sample), the resultant opacity 1 - (1 - a_1')(1 - a_2') and the composited
intensity C_1 a_1' + (1 - a_1') C_2 a_2' of the corrections none / lacroute / newman / exact,
next to the unit-sampled voxel (opacity a_1, intensity a_1^2). Computed with the plugin's own
float32 Dr.Jit corrections.

Outputs: figures/fig3_voxel_surfaces.png (heat maps, rows: opacity, intensity, difference
to unit), .csv (every 5th value pair), .json (summary, e.g. max |newman - exact|).

Usage: python scripts/fig3_voxel_surfaces.py
"""

from __future__ import annotations

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTION_FUNCTIONS, CORRECTIONS

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "fig3_voxel_surfaces"
#: The corrections the paper's figure compares (geometric is this project's).
MODES = tuple(m for m in CORRECTIONS if m != "geometric")
LEVELS = 256  # 8-bit values
CSV_STRIDE = 5


def compute() -> dict[str, np.ndarray]:


    v1, v2 = np.meshgrid(np.arange(LEVELS), np.arange(LEVELS), indexing="ij")
    a = [(v / 255.0).astype(np.float32).ravel() for v in (v1, v2)]
    out = {"v1": v1, "v2": v2, "unit_opacity": a[0].reshape(v1.shape),
           "unit_intensity": (a[0] ** 2).reshape(v1.shape)}
    for mode in MODES:
        corrected = CORRECTION_FUNCTIONS[mode]([mi.Float(x) for x in a])
        dr.eval(corrected)
        c1, c2 = (np.asarray(c, np.float64) for c in corrected)
        out[f"{mode}_opacity"] = (1.0 - (1.0 - c1) * (1.0 - c2)).reshape(v1.shape)
        out[f"{mode}_intensity"] = (a[0] * c1 + (1.0 - c1) * a[1] * c2).reshape(v1.shape)
    return out


def plot(data: dict[str, np.ndarray], path) -> None:


    columns = ("unit", *MODES)
    fig, axes = plt.subplots(3, len(columns), figsize=(3.0 * len(columns) + 1.0, 8.4),
                             constrained_layout=True)
    # the opacity differences reach -1 .. 1 (lacroute and none): a symmetric full scale
    limit = max(float(np.abs(data[f"{m}_opacity"] - data["unit_opacity"]).max())
                for m in columns) or 1.0
    for i, (key, title, cmap, lim) in enumerate([
        ("opacity", "opacity", "viridis", (0, 1)),
        ("intensity", "intensity", "magma", (0, 1)),
    ]):
        for j, mode in enumerate(columns):
            ax = axes[i, j]
            im = ax.imshow(data[f"{mode}_{key}"], origin="lower", cmap=cmap, vmin=lim[0],
                           vmax=lim[1], extent=(0, 255, 0, 255))
            ax.contour(data[f"{mode}_{key}"], levels=8, colors="w", linewidths=0.4,
                       extent=(0, 255, 0, 255))
            ax.set_title(f"{mode}: {title}", fontsize=9)
        fig.colorbar(im, ax=axes[i, :].tolist(), shrink=0.8, label=title)
    for j, mode in enumerate(columns):
        diff = data[f"{mode}_opacity"] - data["unit_opacity"]
        im = axes[2, j].imshow(diff, origin="lower", cmap="RdBu_r", vmin=-limit, vmax=limit,
                               extent=(0, 255, 0, 255))
        axes[2, j].set_title(f"{mode}: opacity - unit (max |.| {np.abs(diff).max():.2f})",
                             fontsize=9)
        for ax in axes[:, j]:
            ax.set_xlabel("v2 (second sample)", fontsize=7)
            ax.set_ylabel("v1 (unit sample)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.colorbar(im, ax=axes[2, :].tolist(), shrink=0.8, label="opacity - unit")
    fig.suptitle("N = 2 voxel over all 8-bit sample pairs (gray transfer function)")
    fig.savefig(path, dpi=110)


def main() -> None:
    run = harness.start(NAME, __doc__)
    data = compute()
    sl = (slice(None, None, CSV_STRIDE), slice(None, None, CSV_STRIDE))
    keys = [k for k in data if k not in ("v1", "v2")]
    rows = [{"v1": int(a), "v2": int(b), **{k: f"{data[k][sl].ravel()[i]:.6f}" for k in keys}}
            for i, (a, b) in enumerate(zip(data["v1"][sl].ravel(), data["v2"][sl].ravel(),
                                           strict=True))]
    summary = {
        "max_abs_newman_minus_exact_opacity": float(np.abs(
            data["newman_opacity"] - data["exact_opacity"]).max()),
        "max_abs_newman_minus_exact_intensity": float(np.abs(
            data["newman_intensity"] - data["exact_intensity"]).max()),
        "max_abs_exact_minus_unit_opacity": float(np.abs(
            data["exact_opacity"] - data["unit_opacity"]).max()),
        "max_abs_lacroute_minus_unit_opacity": float(np.abs(
            data["lacroute_opacity"] - data["unit_opacity"]).max()),
        "max_none_minus_unit_opacity": float((data["none_opacity"]
                                              - data["unit_opacity"]).max()),
        "newman_opacity_when_v1_is_0_max": float(data["newman_opacity"][0].max()),
        "lacroute_opacity_when_v1_is_0_max": float(data["lacroute_opacity"][0].max()),
    }
    run.finish(rows, plot=lambda path: plot(data, path), **summary)
    for k, v in summary.items():
        print(f"{k}: {v:.3g}")


if __name__ == "__main__":
    main()
