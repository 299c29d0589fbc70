"""The user's path against VTK's CPU ray caster: packed grid, gray and shaded, every view.

A user's volume goes through ``load_volume`` into the packed ``opacorr_grid`` (1 byte a voxel
for 8-bit data), often shaded. This script times that path side by side with the float32
path (``plugin_dict(compact=False)``: Mitsuba's ``gridvolume`` and, shaded, the 16-byte
gradient table) and with VTK's ``vtkFixedPointVolumeRayCastMapper`` (the ``bench`` extra), on
the same volume, image, views, sample distance (voxel / N) and transfer function:

- data: ``random`` 8-bit noise, ``random16`` (12-bit noise in 16 bits: a CT's range, no
  lookup tables), ``structured`` (the engine resampled to the size, nearest) or a real CT
  from ``../shared/data`` at its own size (``foot`` 256^3, ``engine`` 256^2 x 128,
  ``lobster`` 301 x 324 x 56, ``tooth`` 103 x 94 x 161: 8-bit, through ``load_volume``);
- ``--sizes`` (default 128, 256, 512; 1024 on request), ``--views`` (default the six axis
  views and 30,20), ``--oversamplings`` (default 1, 2, 5);
- ``gray`` (Eq 7, C = a) and ``shaded`` (ours: Blinn–Phong, the ``grid`` gradient scheme, one
  directional key light; VTK: ``ShadeOn`` with its headlight and its encoded normals);
- lacroute on both sides (VTK's ``ScalarOpacityUnitDistance`` = the voxel spacing), a thin
  opacity ramp ``a = s D/255`` with ``s = min(0.02, 4 / size)`` so that no ray reaches VTK's
  fixed early-termination threshold (~0.992), and our termination off: both sides sample
  every ray through the whole box (16-bit data: the ramp over 0 .. 4095); or, ``--window``,
  the ``window`` preset on both sides (opacity and gray 0 -> 1 over the data's window: Otsu's
  threshold to the 99.5th percentile), our termination at its default 0.99 (VTK's is fixed
  near 0.992).

Per configuration: warm renders interleaved (packed, float32, VTK, packed, ...), medians of
``--repeats``; the first render of each (JIT compile for ours, set-up for VTK) is reported
apart. ``speed_over_vtk`` is VTK's time over ours (> 1: we are faster). Samples per second
are nominal (rays x voxels along the view axis x N), the same for all three. Gray images
are compared (mean absolute pixel difference to VTK, whose 8-bit output and one-voxel
shorter box differ from ours).

Outputs: figures/bench_user_path{suffix}.{png,csv,json} and ``_summary.csv`` (where each
goal stands; ``--redraw`` remakes it and the figure from the CSV).

Usage: python scripts/bench_user_path.py [--sizes 128,256,512] [--views ...]
       [--oversamplings 1,2,5] [--transfers gray,shaded] [--kinds random,structured,foot]
       [--window]
       [--resolution 512] [--repeats 3] [--no-vtk] [--suffix _views]
"""

from __future__ import annotations

import csv
import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np
from bench_scale import CT_VALUE_MAX, benchmark_data  # the real-size benchmark's volumes

from mi_opacorr import corrections, cpu, fastmath, harness, lookup
from mi_opacorr.outputs import write_csv
from mi_opacorr.peers import VTK_SHADING, VtkCaster
from mi_opacorr.transfer import resolve_preset
from mi_opacorr.volume_io import load_volume
from mi_opacorr.volume_scenes import camera_frame, key_light, sensor
from mi_opacorr.volumes import write_vol

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_user_path"
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
#: The real CTs (file in ../shared/data, raw dims x, y, z; all 8-bit).
CTS = {"foot": ("foot/foot_256x256x256_uint8_zfplossy.raw", (256, 256, 256)),
       "engine": ("engine/engine_256x256x128_uint8_aligned.raw", (256, 256, 128)),
       "lobster": ("lobster/lobster_301x324x56_uint8_zfplossy.raw", (301, 324, 56)),
       "tooth": ("tooth/tooth_103x94x161_uint8_zfplossy.raw", (103, 94, 161))}
VIEWS = ("+x", "-x", "+y", "-y", "+z", "-z", "30,20")
#: The goals: our speed over VTK's, gray and shaded, and the spread of the views.
GOALS = {"gray_over_vtk": 4.0, "shaded_over_vtk": 3.0, "views_within": 1.3,
         "packed_over_float32_in_cache": 1.0}
MAX_OPACITY = 0.02  # the thin ramp of bench_vtk/bench_scale, lowered for large sizes below
TERMINATION_FREE_DEPTH = 4.0  # s <= 4 / size: mean transmittance through the box >= e^-2
PATHS = ("packed", "float32")
#: ``--plain``: the packed path without its lookup tables (lookup_memory 0), the lever alone.
PLAIN = "plain"
#: ``--rows``: the packed path with Mitsuba's row order of the rays (ray_order rows): the
#: tiled order's gain, the lever alone.
ROWS = "rows"
#: ``--corner-tables``: the packed path with the 64-bit cell words (one 8-byte read a
#: lookup) and with the face words (two 4-byte reads), beside the table the render picks.
CELLS = "cells"
FACES = "faces"
CORNER_TABLES = {CELLS: lookup.CellWords, FACES: lookup.FaceWords}
#: ``--wide-face-words``: 16-bit data's face words (8 bytes a voxel) wherever they fit in
#: memory; the render takes them in cache only.
WIDE_FACES = "wide_faces"
#: ``--no-reuse``: the packed path without the tiled render's corner reuse (gray, N >= 2,
#: axis views: where the render takes it).
NO_REUSE = "no_reuse"
#: ``--no-axis``: the packed path without the tiled render's axis specialization (gray
#: renders along a grid axis keep their two constant coordinates out of the loop).
NO_AXIS = "no_axis"
#: ``--no-row-words``: the packed path's face shift over the packed words (no face words:
#: 1024^3, 16-bit data) reading a face's 4 rows at every new cell instead of keeping the
#: words that hold their x-neighbours.
NO_ROW_WORDS = "no_row_words"
#: ``--no-row-reads``: the packed path's shaded lookups without lookup tables (1024^3,
#: 16-bit data) reading their 32 values one word each instead of by rows.
NO_ROW_READS = "no_row_reads"
#: ``--uniform``: the packed path with neither corner reuse nor the axis specialization,
#: every view marched alike: the spread of the views before the axis views' levers.
UNIFORM = "uniform"
#: ``--no-twins``: the packed path's renders along y or z marching the grid as stored, not
#: its twin re-stored along the rays (:mod:`mi_opacorr.axis_views`).
NO_TWINS = "no_twins"
#: ``--polynomial``: the packed path with Lacroute's correction by the polynomials at every
#: N (the render takes square roots at N = 2, 4, 8: :func:`mi_opacorr.fastmath.lacroute`).
POLYNOMIAL = "polynomial"


#: The levers timed beside the packed path, each alone: flag -> (paths, what they time).
LEVERS = {
    "--plain": ((PLAIN,), "path without lookup tables"),
    "--rows": ((ROWS,), "scene in Mitsuba's row order"),
    "--corner-tables": ((CELLS, FACES), "scene with each corner table (cell words, face words)"),
    "--no-reuse": ((NO_REUSE,), "scene without corner reuse"),
    "--no-axis": ((NO_AXIS,), "scene without the axis specialization"),
    "--no-row-words": ((NO_ROW_WORDS,), "scene's face shift without kept row words"),
    "--polynomial": ((POLYNOMIAL,), "scene with Lacroute's polynomials at every N"),
    "--no-row-reads": ((NO_ROW_READS,), "scene's shaded lookups reading one word a value"),
    "--wide-face-words": ((WIDE_FACES,), "scene with 16-bit face words at every size"),
    "--uniform": ((UNIFORM,), "scene without the axis views' levers (reuse, axis, twins)"),
    "--no-twins": ((NO_TWINS,), "scene marching y and z views in the grid as stored"),
}


#: The levers reported as the packed path's speed over theirs (``packed_over_<lever>``).
ALONE = (PLAIN, ROWS, NO_REUSE, NO_AXIS, NO_ROW_WORDS, POLYNOMIAL, UNIFORM, NO_ROW_READS,
         WIDE_FACES, NO_TWINS)


def lacroute_polynomial(alphas: list) -> list:
    """Lacroute's correction by the polynomials at every N (``--polynomial``)."""
    if all(fastmath.uses_polynomials(a) for a in alphas):
        return [fastmath.lacroute_polynomial(a, len(alphas)) for a in alphas]
    return corrections.correct_lacroute_precise(alphas)


def levers(args) -> tuple:
    """The paths of the levers asked for on the command line."""
    return sum((paths for flag, (paths, _) in LEVERS.items()
                if getattr(args, flag[2:].replace("-", "_"))), ())


def opacity_scale(size: int) -> float:
    return min(MAX_OPACITY, TERMINATION_FREE_DEPTH / size)


def value_max(kind: str) -> float:
    """The top of the data's range, where the gray ramp reaches its opacity ``scale``."""
    return float(CT_VALUE_MAX) if kind == "random16" else 255.0


def our_scenes(volume, transfer: str, n: int, resolution: int, scale: float,
               paths=PATHS, top: float = 255.0, window: bool = False) -> dict:
    """One scene per path (the grid loaded once each), every view a sensor of it; ``top``:
    the data value where the ramp reaches ``scale``; ``window``: the window preset, with
    early termination."""
    out = {}
    ramp = ({"transfer_function": "window"} if window else
            {"termination_threshold": 1.0, "max_value": top / scale})
    for path in paths:
        scene = {"type": "scene", "integrator": {
            "type": "opacorr", "volume": volume.plugin_dict(compact=path != "float32"),
            "correction": "lacroute", "oversampling": n, "transfer": transfer, **ramp},
            "light": key_light(volume, VIEWS[-1])}
        if path == PLAIN:
            scene["integrator"]["lookup_memory"] = 0.0
        if path == ROWS:
            scene["integrator"]["ray_order"] = "rows"
        if path == POLYNOMIAL:
            scene["integrator"]["correction"] = POLYNOMIAL
        for i, view in enumerate(VIEWS):
            scene[f"view{i}"] = sensor(volume, view, (resolution, resolution))
        out[path] = mi.load_dict(scene)
        grid = out[path].integrator().grid
        if path in CORNER_TABLES and grid.corners is not None:
            grid.corners = CORNER_TABLES[path](grid.data())
        if path == WIDE_FACES and grid.compact and grid.data().layout.bits == 16:
            grid.corners = lookup.FaceWords(grid.data())  # beyond the cache and the budget
        out[path].integrator()._corner_reuse = path not in (NO_REUSE, UNIFORM)
        out[path].integrator()._axis_specialized = path not in (NO_AXIS, UNIFORM)
        out[path].integrator()._row_words = path != NO_ROW_WORDS
        out[path].integrator()._axis_twins = path not in (NO_TWINS, UNIFORM)
        grid.row_reads = path != NO_ROW_READS
    return out


def user_volume(folder: Path, kind: str, size: int) -> tuple:
    """``(file, volume)``: :func:`benchmark_data` written as a user's file (a ``.vol``; 16-bit
    data as raw) and read back by ``load_volume`` (then packed per scene); a real CT read
    from ``../shared/data`` (``file`` None: nothing to delete)."""
    if kind in CTS:
        name, dims = CTS[kind]
        return None, load_volume(DATA / name, dims=dims, dtype="uint8")
    data = benchmark_data(kind, size)
    if data.dtype == np.uint16:
        file = folder / f"{kind}_{size}.raw"
        data.tofile(file)
        return file, load_volume(file, dims=data.shape[::-1], dtype="uint16")
    file = folder / f"{kind}_{size}.vol"
    write_vol(file, data, uint8=True)
    return file, load_volume(file)


def vtk_caster(volume, resolution: int, scale: float, top: float = 255.0,
               window: bool = False) -> VtkCaster:
    """VTK's caster on the volume's own placement (axis-aligned: points on our centres),
    with the ramp or (``window``) the window preset's points."""
    points = {}
    if window:
        tf = resolve_preset("window", volume.data)
        points = {"opacity_points": tf.opacity, "color_points": tf.color}
    return VtkCaster(volume.data, volume.spacing, volume.origin, scale, min(volume.spacing),
                     resolution, top, **points)


def vtk_setup(peer: VtkCaster, volume, view: str, n: int, shaded: bool) -> None:
    """VTK's camera as ours for ``view`` (orthographic, half the image = the sphere's radius)."""
    frame = camera_frame(volume, view)
    peer.look(frame["target"], frame["target"] - 3.0 * frame["radius"] * frame["look"],
              frame["up"], frame["radius"])
    peer.set_oversampling(n)
    peer.set_shading(shaded)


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
    renderers = {path: ours(scene, i) for path, scene in scenes.items()}
    if peer is not None:
        vtk_setup(peer, volume, view, n, transfer == "shaded")
        renderers["vtk"] = peer.render
    first = {k: timed(r) for k, r in renderers.items()}
    times = {k: [] for k in renderers}
    for _ in range(repeats):
        for k, r in renderers.items():
            times[k].append(timed(r))
    median = {k: statistics.median(v) for k, v in times.items()}
    row = {f"{k}_ms": f"{1e3 * v:.1f}" for k, v in median.items()}
    row.update({f"{k}_first_ms": f"{1e3 * v:.0f}" for k, v in first.items()})
    if "float32" in median:
        row["packed_over_float32"] = f"{median['float32'] / median['packed']:.2f}"
    for lever in ALONE:  # what each lever bought
        if lever in median:
            row[f"packed_over_{lever}"] = f"{median[lever] / median['packed']:.2f}"
    if CELLS in median and FACES in median:  # the two corner tables side by side
        row["faces_over_cells"] = f"{median[CELLS] / median[FACES]:.2f}"
    if peer is not None:
        row["packed_over_vtk"] = f"{median['vtk'] / median['packed']:.2f}"
        if "float32" in median:
            row["float32_over_vtk"] = f"{median['vtk'] / median['float32']:.2f}"
        row["mean_abs_difference_vtk"] = ""  # shaded: different lights and normals
        if transfer == "gray":
            image = np.asarray(renderers["packed"]())[..., 0]
            row["mean_abs_difference_vtk"] = f"{np.abs(image - peer.image() * scale).mean():.2e}"
    return row


def summarize(rows: list[dict]) -> list[dict]:
    """Where each goal stands: per transfer and path, the speed over VTK and the share of
    configurations meeting the goal; the lookup tables' gain (``--plain``); the packed path
    over the float32 one at 128^3 (in cache); the spread of the views (slowest over fastest
    packed time, all views and the six axis views) per size, data and N."""
    out = []
    for transfer in ("gray", "shaded"):
        sub = [r for r in rows if r["transfer"] == transfer]
        goal = GOALS[f"{transfer}_over_vtk"]
        for path in PATHS:
            out += stat_row(f"{path}_over_vtk", transfer, column(sub, f"{path}_over_vtk"),
                            goal)
        for measure in [f"packed_over_{lever}" for lever in ALONE] + ["faces_over_cells"]:
            out += stat_row(measure, transfer, column(sub, measure))
        cached = column([r for r in sub if int(r["size"]) == 128], "packed_over_float32")
        out += stat_row("packed_over_float32_128", transfer, cached, 1.0)
        for measure, views in (("views_spread", None), ("axis_views_spread", VIEWS[:6])):
            out += stat_row(measure, transfer, view_spreads(sub, views),
                            GOALS["views_within"], at_most=True)
        # the same spread of VTK's own times and of the row order's, for comparison
        out += stat_row("vtk_views_spread", transfer, view_spreads(sub, None, "vtk_ms"))
        for lever in (ROWS, UNIFORM):
            out += stat_row(f"{lever}_views_spread", transfer,
                            view_spreads(sub, None, f"{lever}_ms"))
    return out


def column(rows: list[dict], key: str) -> list[float]:
    """The values of ``key`` where a row has one."""
    return [float(r[key]) for r in rows if r.get(key)]


def stat_row(measure: str, transfer: str, values: list[float], goal: float | None = None,
             at_most: bool = False) -> list[dict]:
    """One summary row (none without values): min, median, max and, given a goal, the share
    of values reaching it (``at_most``: at or below it)."""
    if not values:
        return []
    met = (np.array(values) <= goal) if at_most else (np.array(values) >= (goal or 0.0))
    return [{"measure": measure, "transfer": transfer, "min": f"{min(values):.2f}",
             "median": f"{np.median(values):.2f}", "max": f"{max(values):.2f}",
             "goal": "" if goal is None else f"{goal:g}",
             "share_meeting_goal": "" if goal is None else f"{np.mean(met):.2f}",
             "configurations": len(values)}]


def view_spreads(rows: list[dict], views, key: str = "packed_ms") -> list[float]:
    """Slowest over fastest time ``key`` across the views (``views`` None: all of them) of
    each size, data and N (none where a row lacks the time)."""
    groups = {}
    for r in rows:
        if (views is None or r["view"] in views) and r.get(key):
            groups.setdefault((r["size"], r["kind"], r["oversampling"]), []).append(
                float(r[key]))
    return [max(v) / min(v) for v in groups.values() if len(v) > 1]


def plot(rows: list[dict], path) -> None:
    if not any(r.get("packed_over_vtk") for r in rows):
        return plot_views(rows, path)
    sizes = sorted({int(r["size"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), constrained_layout=True, sharey=True)
    for ax, transfer in zip(axes, ("gray", "shaded"), strict=True):
        kinds = sorted({r["kind"] for r in rows})
        for kind, marker in zip(kinds, "osD^v<>pPX*", strict=False):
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


def plot_views(rows: list[dict], path) -> None:
    """Without VTK: our render time per configuration and view (packed, and without its
    lookup tables where timed)."""
    keys = sorted({(r["transfer"], int(r["size"]), int(r["oversampling"])) for r in rows})
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3.4),
                             constrained_layout=True, squeeze=False)
    for ax, (transfer, size, n) in zip(axes[0], keys, strict=True):
        sub = [r for r in rows if (r["transfer"], int(r["size"]), int(r["oversampling"]))
               == (transfer, size, n)]
        x = np.arange(len(sub))
        ax.bar(x - 0.2, [float(r["packed_ms"]) for r in sub], 0.4, label="packed")
        for key, label in (("plain_ms", "no lookup tables"), ("rows_ms", "Mitsuba's row order"),
                           ("cells_ms", "cell words"), ("no_reuse_ms", "no corner reuse"),
                           ("float32_ms", "float32 path")):
            if sub[0].get(key):
                ax.bar(x + 0.2, [float(r[key]) for r in sub], 0.4, label=label)
                break
        ax.set_xticks(x, [f"{r['view']}\n{r['kind'][:6]}" for r in sub], fontsize=6)
        ax.set_title(f"{transfer}, {size}³, N = {n}", fontsize=8)
        ax.set_ylabel("median render (ms)")
    axes[0][0].legend(fontsize=6)
    fig.savefig(path, dpi=120)


def measure_volume(args, volume, kind: str, size: int, views: list[str]) -> list[dict]:
    """Every transfer, N and view of one volume (``size``: its largest dimension)."""
    scale = opacity_scale(size)
    top = value_max(kind)
    peer = None if args.no_vtk else vtk_caster(volume, args.resolution, scale, top,
                                               args.window)
    rows = []
    for transfer in args.transfers.split(","):
        for n in (int(v) for v in args.oversamplings.split(",")):
            paths = PATHS[:1 if args.no_float32 else 2] + levers(args)
            scenes = our_scenes(volume, transfer, n, args.resolution, scale, paths, top,
                                args.window)
            for view in views:
                row = {"size": size, "kind": kind, "dims": "x".join(map(str, volume.dims)),
                       "tf": "window" if args.window else "thin ramp", "transfer": transfer,
                       "view": view, "oversampling": n,
                       **measure(volume, scenes, peer, view, VIEWS.index(view), n, transfer,
                                 args.repeats, 1.0 if args.window else scale),
                       "read_strategy": scenes["packed"].integrator().read_choice["strategy"]}
                samples = args.resolution**2 * size * n
                row["packed_msamples_per_s"] = f"{samples / float(row['packed_ms']) / 1e3:.0f}"
                row["opacity_scale"] = "" if args.window else f"{scale:g}"
                row["cpu"] = cpu.describe()
                rows.append(row)
                print(row, flush=True)
            del scenes
    return rows


def configure(parser) -> None:
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--kinds", default="random,structured")
    parser.add_argument("--transfers", default="gray,shaded")
    parser.add_argument("--views", default=",".join(VIEWS).replace("30,20", "oblique"),
                        help="comma-separated; 'oblique' is the 30,20 view")
    parser.add_argument("--oversamplings", default="1,2,5")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--window", action="store_true",
                        help="the window preset on both sides, with early termination")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-vtk", action="store_true", help="ours only (packed vs float32)")
    parser.add_argument("--suffix", default="",
                        help="write bench_user_path<suffix>.* (e.g. _views, _1024)")
    parser.add_argument("--no-float32", action="store_true",
                        help="leave the float32 path out (its shaded 16-byte table needs more "
                        "than 2^32 floats at 1024^3)")
    for flag, (_, what) in LEVERS.items():
        parser.add_argument(flag, action="store_true", help=f"also time the packed {what}")
    parser.add_argument("--redraw", action="store_true",
                        help="redraw the figure and the summary from the committed CSV")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    args = run.args
    corrections.register_correction(POLYNOMIAL, lacroute_polynomial)
    if args.redraw:
        with open(run.path(args.suffix)) as f:
            rows = list(csv.DictReader(f))
        write_csv(run.path(f"{args.suffix}_summary"), summarize(rows))
        plot(rows, run.path(args.suffix, "png"))
        return
    views = [v.replace("oblique", "30,20") for v in args.views.split(",")]
    rows = []
    done_cts = set()  # a real CT has its own size: measured once
    with tempfile.TemporaryDirectory(prefix="bench-user-path-") as tmp:
        for size in (int(s) for s in args.sizes.split(",")):
            for kind in args.kinds.split(","):
                if kind in done_cts:
                    continue
                file, volume = user_volume(Path(tmp), kind, size)
                row_size = size
                if kind in CTS:  # its own size (the loop's size stays for the next kinds)
                    done_cts.add(kind)
                    row_size = max(volume.dims)
                rows += measure_volume(args, volume, kind, row_size, views)
                if file is not None:
                    file.unlink()
    vtk_version = None
    if not args.no_vtk:
        import vtk

        vtk_version = vtk.vtkVersion.GetVTKVersion()
    write_csv(run.path(f"{args.suffix}_summary"), summarize(rows))
    run.finish(rows, plot=lambda path: plot(rows, path), suffix=args.suffix,
               vtk=vtk_version, goals=GOALS,
               resolution=args.resolution, repeats=args.repeats, vtk_shading=VTK_SHADING)


if __name__ == "__main__":
    main()
