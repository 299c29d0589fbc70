"""The user's path against VTK's CPU ray caster: packed grid, gray and shaded, every view.

A user's volume goes through ``load_volume`` into the packed ``opacorr_grid`` (1 byte a voxel
for 8-bit data), often shaded. This script times that path side by side with the float32
path (``plugin_dict(compact=False)``: Mitsuba's ``gridvolume`` and, shaded, the 16-byte
gradient table) and with VTK's ``vtkFixedPointVolumeRayCastMapper`` (the ``bench`` extra), on
the same volume, image, views, sample distance (voxel / N) and transfer function:

- data: ``random`` 8-bit noise or ``structured`` (the engine resampled to the size, nearest);
- ``--sizes`` (default 128, 256, 512; 1024 on request), ``--views`` (default the six axis
  views and 30,20), ``--oversamplings`` (default 1, 2, 5);
- ``gray`` (Eq 7, C = a) and ``shaded`` (ours: Blinn–Phong, the ``grid`` gradient scheme, one
  directional key light; VTK: ``ShadeOn`` with its headlight and its encoded normals);
- lacroute on both sides (VTK's ``ScalarOpacityUnitDistance`` = the voxel spacing), a thin
  opacity ramp ``a = s D/255`` with ``s = min(0.02, 4 / size)`` so that no ray reaches VTK's
  fixed early-termination threshold (~0.992), and our termination off: both sides sample
  every ray through the whole box.

Per configuration: warm renders interleaved (packed, float32, VTK, packed, ...), medians of
``--repeats``; the first render of each (JIT compile for ours, set-up for VTK) is reported
apart. ``speed_over_vtk`` is VTK's time over ours (> 1: we are faster). Samples per second
are nominal (rays x voxels along the view axis x N), the same for all three. Gray images
are compared (mean absolute pixel difference to VTK, whose 8-bit output and one-voxel
shorter box differ from ours).

Outputs: figures/bench_user_path.{png,csv,json}.

Usage: python scripts/bench_user_path.py [--sizes 128,256,512] [--views ...]
       [--oversamplings 1,2,5] [--transfers gray,shaded] [--kinds random,structured]
       [--resolution 512] [--repeats 3] [--no-vtk]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import harness
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import camera_frame, key_light, sensor
from mi_opacorr.volumes import write_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_user_path"
VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z", "30,20")
#: Issue 24's goals: our speed over VTK's, gray and shaded, and the spread of the views.
GOALS = {"gray_over_vtk": 4.0, "shaded_over_vtk": 3.0, "views_within": 1.3,
         "packed_over_float32_in_cache": 1.0}
MAX_OPACITY = 0.02  # the thin ramp of bench_vtk/bench_scale, lowered for large sizes below
TERMINATION_FREE_DEPTH = 4.0  # s <= 4 / size: mean transmittance through the box >= e^-2
PATHS = ("packed", "float32")
SHADING = {"ambient": 0.1, "diffuse": 0.7, "specular": 0.2, "specular_power": 10.0}


def opacity_scale(size: int) -> float:
    return min(MAX_OPACITY, TERMINATION_FREE_DEPTH / size)


def make_volume(kind: str, size: int) -> np.ndarray:
    """``size^3`` 8-bit data [z, y, x]: random noise, or the engine resampled (nearest)."""
    from mi_opacorr import datasets

    if kind == "random":
        return np.random.default_rng(size).integers(0, 256, (size,) * 3, dtype=np.uint8)
    engine, _ = datasets.load_dataset("engine")
    index = [np.minimum((np.arange(size) * n) // size, n - 1) for n in engine.shape]
    return engine[np.ix_(*index)].astype(np.uint8)


def our_scenes(volume, transfer: str, n: int, resolution: int, scale: float) -> dict:
    """One scene per path (the grid loaded once each), every view a sensor of it."""
    out = {}
    for path in PATHS:
        scene = {"type": "scene", "integrator": {
            "type": "opacorr", "volume": volume.plugin_dict(compact=path == "packed"),
            "correction": "lacroute", "oversampling": n, "termination_threshold": 1.0,
            "max_value": 255.0 / scale, "transfer": transfer},
            "light": key_light(volume, VIEWS[-1])}
        for i, view in enumerate(VIEWS):
            scene[f"view{i}"] = sensor(volume, view, (resolution, resolution))
        out[path] = mi.load_dict(scene)
    return out


class Vtk:
    """VTK's CPU fixed-point ray caster on the same world placement as our volume."""

    def __init__(self, data: np.ndarray, resolution: int, scale: float) -> None:
        import vtk  # the optional peer (bench extra)
        from vtk.util import numpy_support

        self.vtk, self.numpy_support, self.resolution = vtk, numpy_support, resolution
        image = vtk.vtkImageData()
        image.SetDimensions(*data.shape[::-1])
        image.SetSpacing(1.0, 1.0, 1.0)  # Volume(data): voxel i's centre at world i
        image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(
            data.ravel(), deep=False, array_type=vtk.VTK_UNSIGNED_CHAR))
        self.data = data  # VTK borrows the buffer
        self.mapper = vtk.vtkFixedPointVolumeRayCastMapper()
        self.mapper.SetInputData(image)
        self.mapper.SetAutoAdjustSampleDistances(0)
        self.mapper.SetLockSampleDistanceToInputSpacing(0)
        self.mapper.SetImageSampleDistance(1.0)
        color = vtk.vtkColorTransferFunction()
        color.AddRGBPoint(0.0, 0.0, 0.0, 0.0)
        color.AddRGBPoint(255.0, 1.0, 1.0, 1.0)
        opacity = vtk.vtkPiecewiseFunction()
        opacity.AddPoint(0.0, 0.0)
        opacity.AddPoint(255.0, scale)
        self.prop = vtk.vtkVolumeProperty()
        self.prop.SetColor(color)
        self.prop.SetScalarOpacity(opacity)
        self.prop.SetInterpolationTypeToLinear()
        self.prop.SetScalarOpacityUnitDistance(1.0)  # Lacroute per voxel, like ours
        self.prop.SetAmbient(SHADING["ambient"])
        self.prop.SetDiffuse(SHADING["diffuse"])
        self.prop.SetSpecular(SHADING["specular"])
        self.prop.SetSpecularPower(SHADING["specular_power"])
        self.volume = vtk.vtkVolume()
        self.volume.SetMapper(self.mapper)
        self.volume.SetProperty(self.prop)
        self.renderer = vtk.vtkRenderer()
        self.renderer.AddVolume(self.volume)
        self.window = vtk.vtkRenderWindow()
        self.window.SetOffScreenRendering(1)
        self.window.AddRenderer(self.renderer)
        self.window.SetSize(resolution, resolution)

    def setup(self, volume, view: str, n: int, shaded: bool) -> None:
        frame = camera_frame(volume, view)
        camera = self.renderer.GetActiveCamera()
        camera.ParallelProjectionOn()
        camera.SetFocalPoint(*frame["target"])
        camera.SetPosition(*(frame["target"] - 3.0 * frame["radius"] * frame["look"]))
        camera.SetViewUp(*frame["up"])
        camera.SetParallelScale(frame["radius"])  # half the image height, as ours
        self.renderer.ResetCameraClippingRange()
        self.mapper.SetSampleDistance(1.0 / n)
        self.prop.SetShade(int(shaded))

    def render(self) -> None:
        self.volume.Modified()  # no cached image: every call ray casts again
        self.window.Render()

    def image(self) -> np.ndarray:
        values = self.vtk.vtkFloatArray()
        r = self.resolution
        self.window.GetRGBAPixelData(0, 0, r - 1, r - 1, 1, values)
        rgba = self.numpy_support.vtk_to_numpy(values).reshape(r, r, 4)
        return rgba[::-1, :, 0].astype(np.float64)  # VTK's rows start at the bottom


def timed(render) -> float:
    t0 = time.perf_counter()
    render()
    return time.perf_counter() - t0


def ours(scene, i: int):
    def render():
        image = mi.render(scene, sensor=i)
        dr.eval(image)
        dr.sync_thread()
        return image
    return render


def measure(volume, scenes: dict, peer, view: str, i: int, n: int, transfer: str,
            repeats: int, scale: float) -> dict:
    """One view at one N: first and warm median times of every renderer, interleaved."""
    renderers = {path: ours(scenes[path], i) for path in PATHS}
    if peer is not None:
        peer.setup(volume, view, n, transfer == "shaded")
        renderers["vtk"] = peer.render
    first = {k: timed(r) for k, r in renderers.items()}
    times = {k: [] for k in renderers}
    for _ in range(repeats):
        for k, r in renderers.items():
            times[k].append(timed(r))
    median = {k: statistics.median(v) for k, v in times.items()}
    row = {f"{k}_ms": f"{1e3 * v:.1f}" for k, v in median.items()}
    row.update({f"{k}_first_ms": f"{1e3 * v:.0f}" for k, v in first.items()})
    row["packed_over_float32"] = f"{median['float32'] / median['packed']:.2f}"
    if peer is not None:
        row["packed_over_vtk"] = f"{median['vtk'] / median['packed']:.2f}"
        row["float32_over_vtk"] = f"{median['vtk'] / median['float32']:.2f}"
        if transfer == "gray":
            image = np.asarray(renderers["packed"]())[..., 0]
            row["mean_abs_difference_vtk"] = f"{np.abs(image - peer.image() * scale).mean():.2e}"
    return row


def plot(rows: list[dict], path) -> None:
    sizes = sorted({int(r["size"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True, sharey=True)
    for ax, transfer in zip(axes, ("gray", "shaded"), strict=True):
        for kind, marker in (("random", "o"), ("structured", "s")):
            for n, color in zip((1, 2, 5), ("C0", "C1", "C2"), strict=True):
                sub = [r for r in rows if r["transfer"] == transfer and r["kind"] == kind
                       and int(r["oversampling"]) == n and r.get("packed_over_vtk")]
                if not sub:
                    continue
                x = [sizes.index(int(r["size"])) + 0.05 * (n - 2) for r in sub]
                ax.plot(x, [float(r["packed_over_vtk"]) for r in sub], marker, color=color,
                        alpha=0.6, ms=4, label=f"{kind}, N = {n}")
        goal = GOALS[f"{transfer}_over_vtk"]
        ax.axhline(goal, color="k", ls="--", lw=0.8, label=f"goal {goal:g}x")
        ax.axhline(1.0, color="gray", lw=0.5)
        ax.set_xticks(range(len(sizes)), [f"{s}³" for s in sizes])
        ax.set_title(f"{transfer}: packed grid's speed over VTK (every view)", fontsize=9)
        ax.set_xlabel("volume")
    axes[0].set_ylabel("VTK time / our time")
    axes[1].legend(fontsize=6, ncol=2)
    fig.savefig(path, dpi=120)


def configure(parser) -> None:
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--kinds", default="random,structured")
    parser.add_argument("--transfers", default="gray,shaded")
    parser.add_argument("--views", default=",".join(VIEWS).replace("30,20", "oblique"),
                        help="comma-separated; 'oblique' is the 30,20 view")
    parser.add_argument("--oversamplings", default="1,2,5")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-vtk", action="store_true", help="ours only (packed vs float32)")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    views = [v.replace("oblique", "30,20") for v in args.views.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-user-path-") as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            scale = opacity_scale(size)
            for kind in args.kinds.split(","):
                data = make_volume(kind, size)
                file = Path(tmp) / f"{kind}_{size}.vol"
                write_vol(file, data, uint8=True)
                volume = load_volume(file)  # the user's path: read, then packed per scene
                peer = None if args.no_vtk else Vtk(data, args.resolution, scale)
                for transfer in args.transfers.split(","):
                    for n in (int(v) for v in args.oversamplings.split(",")):
                        scenes = our_scenes(volume, transfer, n, args.resolution, scale)
                        for view in views:
                            row = {"size": size, "kind": kind, "transfer": transfer,
                                   "view": view, "oversampling": n,
                                   **measure(volume, scenes, peer, view, VIEWS.index(view),
                                             n, transfer, args.repeats, scale)}
                            samples = args.resolution**2 * size * n
                            row["packed_msamples_per_s"] = (
                                f"{samples / float(row['packed_ms']) / 1e3:.0f}")
                            row["opacity_scale"] = f"{scale:g}"
                            rows.append(row)
                            print(row, flush=True)
                        del scenes
                file.unlink()
    vtk_version = None
    if not args.no_vtk:
        import vtk

        vtk_version = vtk.vtkVersion.GetVTKVersion()
    run.finish(rows, plot=lambda path: plot(rows, path), vtk=vtk_version, goals=GOALS,
               resolution=args.resolution, repeats=args.repeats, shading=SHADING)


if __name__ == "__main__":
    main()
