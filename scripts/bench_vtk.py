"""Side-by-side benchmark against VTK's CPU ray caster (vtkFixedPointVolumeRayCastMapper).

Optional peer (``pip install -e .[bench]``, the ``vtk`` wheel renders offscreen on the CPU
without a GPU). Same volume, image, sample distance and transfer function on both sides:
Marschner–Lobb 256^3 (8-bit), 512^2 orthographic view along -z framing the volume, sample
distance voxel / N, thin gray linear transfer function (opacity 0.02 D/255 per voxel; this
package's gray colour is its opacity, VTK's colour table is 0..1, so VTK's image is scaled
by 0.02 for the comparison: C differs by that constant factor only), early termination at
0.99 here and VTK's own (~0.992). VTK's ``ScalarOpacityUnitDistance`` is the voxel spacing, so
it applies Lacroute's correction per voxel like ``correction = lacroute``.

Timed warm and interleaved (ours, VTK, ours, ...), medians of ``--repeats``; first renders
(JIT compile for us, set-up for VTK) reported apart. Samples per second are nominal ray
samples, rays x (volume depth in voxels) x N, identical for both. Also reported: the mean
absolute pixel difference between the two renders and each renderer's image-mean drift from
N = 1 to N = 2, 5, 10, 20.

VTK's volume spans its points (the outer voxel centres) while Mitsuba's grid box spans the
cells, so VTK's rays are one voxel shorter (of 256); VTK composites in 15-bit fixed point
and returns an 8-bit image. Both show up in the pixel difference.

Outputs: figures/bench_vtk.{csv,json}.

Usage: python scripts/bench_vtk.py [--grid 256] [--resolution 512] [--repeats 3]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.peers import VtkCaster
from mi_opacorr.scenes import ensure_marschner_lobb, orthographic_sensor
from mi_opacorr.volumes import marschner_lobb_grid

NAME = "bench_vtk"
OPACITY_SCALE = 0.02
TIMED_N = 5
DRIFT_N = (1, 2, 5, 10, 20)


class VtkRenderer(VtkCaster):
    """VTK's CPU fixed-point ray caster set up like our scene: the grid's points at our cell
    centres of the box [-1, 1]^3, looked at along -z."""

    def __init__(self, grid: np.ndarray, resolution: int) -> None:
        n = grid.shape[0]
        self.spacing = 2.0 / n
        super().__init__(grid, (self.spacing,) * 3, (-1.0 + self.spacing / 2.0,) * 3,
                         OPACITY_SCALE, self.spacing, resolution)
        self.look((0.0, 0.0, 0.0), (0.0, 0.0, 4.0), (0.0, 1.0, 0.0), 1.0)


def our_scene(volume_path: str, resolution: int, n: int):


    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "opacorr", "correction": "lacroute", "oversampling": n,
                       "max_value": 255.0 / OPACITY_SCALE,
                       "volume": {"type": "gridvolume", "filename": volume_path,
                                  "to_world": mi.ScalarTransform4f().scale(2.0)
                                  .translate([-0.5] * 3)}},
        "sensor": orthographic_sensor(resolution),
    })


def configure(parser) -> None:
    parser.add_argument("--grid", type=int, default=256)
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    try:
        import vtk
    except ImportError as e:
        raise SystemExit("bench_vtk: needs the optional peer: pip install -e .[bench]") from e
    grid = marschner_lobb_grid(args.grid)  # 8-bit values as float32
    path = ensure_marschner_lobb(args.grid)
    peer = VtkRenderer(grid, args.resolution)
    samples = args.resolution**2 * args.grid  # per unit of N

    def ours_render(scene) -> np.ndarray:
        image = mi.render(scene)
        dr.eval(image)
        dr.sync_thread()
        return image

    rows, means = [], {}
    for n in DRIFT_N:
        scene = our_scene(str(path), args.resolution, n)
        peer.set_oversampling(n)
        first = {}
        t0 = time.perf_counter()
        ours = np.array(ours_render(scene))[..., 0]
        first["ours"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        peer.render()
        first["vtk"] = time.perf_counter() - t0
        theirs = peer.image() * OPACITY_SCALE
        times = {"ours": [], "vtk": []}
        for _ in range(args.repeats if n == TIMED_N else 1):
            t0 = time.perf_counter()
            ours_render(scene)
            times["ours"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            peer.render()
            times["vtk"].append(time.perf_counter() - t0)
        median = {k: statistics.median(v) for k, v in times.items()}
        means[n] = (float(ours.mean()), float(theirs.mean()))
        rows.append({
            "oversampling": n, "repeats": len(times["ours"]),
            "ours_ms": f"{1e3 * median['ours']:.1f}", "vtk_ms": f"{1e3 * median['vtk']:.1f}",
            "vtk_over_ours": f"{median['vtk'] / median['ours']:.2f}",
            "ours_msamples_per_s": f"{samples * n / median['ours'] / 1e6:.0f}",
            "vtk_msamples_per_s": f"{samples * n / median['vtk'] / 1e6:.0f}",
            "ours_first_ms": f"{1e3 * first['ours']:.0f}",
            "vtk_first_ms": f"{1e3 * first['vtk']:.0f}",
            "mean_abs_difference": f"{np.abs(ours - theirs).mean():.3e}",
            "ours_image_mean": f"{means[n][0]:.6g}", "vtk_image_mean": f"{means[n][1]:.6g}",
            "ours_drift_percent": f"{100 * (means[n][0] / means[1][0] - 1):+.3f}",
            "vtk_drift_percent": f"{100 * (means[n][1] / means[1][1] - 1):+.3f}",
        })
        print(rows[-1], flush=True)
    run.finish(rows, vtk=vtk.vtkVersion.GetVTKVersion(), grid=args.grid,
                  resolution=args.resolution, timed_oversampling=TIMED_N,
                  opacity_scale=OPACITY_SCALE,
                  samples="rays x grid depth x N (nominal, both sides)")


if __name__ == "__main__":
    main()
