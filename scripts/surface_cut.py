"""A surface through the volume: each correction's error at the voxel the surface cuts .

Marschner–Lobb 64^3 (8-bit, the paper's test volume), gray Eq 7, orthographic along -z at
``--resolution``^2, early termination off, unit samples at the start of each unit step
(``sample_offset = 0``: as N grows Lacroute's samples tile the ray, so its limit is the gold
standard). A diffuse rectangle, unlit (its nested ``path`` radiance is 0), cuts the volume
at z = -f voxels for f in :data:`CUT_FRACTIONS` (not voxel aligned: the cut voxel keeps
only its samples in front of the plane). The gold standard integrates the analytic density
exactly up to the plane (:func:`mi_opacorr.gold.gold_intensity` with ``t_max``); the same
renders without the plane against the whole gold standard are the baseline. Against the
analytic density the 8-bit grid's reconstruction error dominates, so a second reference
integrates the grid's own trilinear reconstruction the same way (``reference =
reconstruction``): there what the cut adds to each correction's error shows. The rule of the
per-voxel corrections: the voxel is corrected from all N samples, and only the samples in
front of the plane are composited (their corrected opacities unchanged). Per correction and
N: the mean and max |render - gold| over the pixels, with and without the plane.

Outputs: figures/surface_cut.{png,csv,json}.

Usage: python scripts/surface_cut.py [--resolution 128] [--oversampling 1,2,3,5,8]
"""

from __future__ import annotations

import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.gold import gold_intensity
from mi_opacorr.grid import volume_to_local
from mi_opacorr.parameters import MODES
from mi_opacorr.scenes import camera_rays, default_scene
from mi_opacorr.twin.grid import Grid

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "surface_cut"
GRID = 64
VOXEL = 2.0 / GRID  # world size of one voxel of the [-1, 1]^3 box
#: Where the plane cuts the voxel below z = 0 (a voxel boundary), in voxels from it.
CUT_FRACTIONS = (0.1, 0.35, 0.6, 0.85)
NO_CUT = "none"


def plane(z: float) -> dict:
    """An unlit diffuse rectangle at depth ``z`` covering the whole view."""
    return {"type": "rectangle",
            "to_world": mi.ScalarTransform4f().translate([0.0, 0.0, z]).scale(2.0)}


def scene_for(resolution: int, mode: str, n: int, z_cut: float | None):
    d = default_scene(resolution=resolution, correction=mode, oversampling=n,
                      sample_offset=0.0, termination_threshold=1.0, grid=GRID)
    if z_cut is not None:
        d["cut"] = plane(z_cut)
    return mi.load_dict(d)


REFERENCES = ("analytic", "reconstruction")


def reconstruction(scene):
    """The grid's trilinear reconstruction as a density of world points, normalized by M."""
    integrator = scene.integrator()
    data = np.asarray(mi.traverse(integrator.volume)["data"], np.float64)[..., 0]
    grid = Grid(data, volume_to_local(integrator.volume))
    M = np.asarray(grid.to_local)

    def density(x, y, z):
        p = np.stack([x, y, z], axis=-1) @ M[:3, :3].T + M[:3, 3]
        return grid.trilinear(p) / integrator.max_value
    return density


def golds(resolution: int, depths: dict) -> dict:
    """Both references per cut (and without one), on the camera's pixel centres."""
    scene = scene_for(resolution, "none", 1, None)
    origins, directions, shape = camera_rays(scene)
    unit = scene.integrator().unit_step
    densities = {"analytic": {}, "reconstruction": {"density": reconstruction(scene)}}
    out = {}
    for reference, density in densities.items():
        for label, z in depths.items():
            t_max = None if z is None else (z - origins[:, 2]) / directions[:, 2]
            out[reference, label] = gold_intensity(origins, directions, unit_step=unit,
                                                   t_max=t_max, **density)[0].reshape(shape)
    return out


def compute(resolution: int, oversamplings: list[int]) -> list[dict]:
    depths = {f"{f:g}": -f * VOXEL for f in CUT_FRACTIONS} | {NO_CUT: None}
    gold = golds(resolution, depths)
    rows = []
    for mode in MODES:
        for n in oversamplings:
            for label, z in depths.items():
                image = np.array(mi.render(scene_for(resolution, mode, n, z)))[..., 0]
                for reference in REFERENCES:
                    error = np.abs(image - gold[reference, label])
                    rows.append({"reference": reference, "correction": mode,
                                 "oversampling": n, "cut_voxels": label,
                                 "mean_abs_error": f"{error.mean():.6f}",
                                 "max_abs_error": f"{error.max():.6f}",
                                 "reference_mean": f"{gold[reference, label].mean():.6f}"})
            print(rows[-2:], flush=True)
    return rows


def plot(rows: list[dict], path) -> None:
    """Mean |error| against N per correction and reference: mean over the cuts (solid), no
    cut (dashed)."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    for ax, reference in zip(axes, REFERENCES, strict=True):
        for k, mode in enumerate(dict.fromkeys(r["correction"] for r in rows)):
            mine = [r for r in rows if r["correction"] == mode and r["reference"] == reference]
            ns = sorted({int(r["oversampling"]) for r in mine})
            cut = [np.mean([float(r["mean_abs_error"]) for r in mine
                            if int(r["oversampling"]) == n and r["cut_voxels"] != NO_CUT])
                   for n in ns]
            whole = [float(r["mean_abs_error"]) for n in ns for r in mine
                     if int(r["oversampling"]) == n and r["cut_voxels"] == NO_CUT]
            ax.semilogy(ns, cut, "-o", color=f"C{k}", label=f"{mode}, cut")
            ax.semilogy(ns, whole, "--", color=f"C{k}", alpha=0.6)
        ax.set_xlabel("oversampling N")
        ax.set_ylabel("mean |render - reference|")
        ax.set_title(f"against the {reference} integral up to the plane\n(solid: mean over "
                     f"{len(CUT_FRACTIONS)} cut depths; dashed: no plane)", fontsize=10)
        ax.legend(fontsize=7, ncol=2)
    fig.suptitle("Marschner–Lobb 64³ (8-bit) cut by a plane through a voxel", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--oversampling", default="1,2,3,5,8")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    oversamplings = [int(n) for n in run.args.oversampling.split(",")]
    rows = compute(run.args.resolution, oversamplings)
    run.finish(rows, plot=lambda path: plot(rows, path), cut_fractions=list(CUT_FRACTIONS),
               rule="per-voxel corrections from all N samples; samples behind the plane "
                    "dropped", gold="gold_intensity up to the plane (Richardson, 32 substeps)")


if __name__ == "__main__":
    main()
