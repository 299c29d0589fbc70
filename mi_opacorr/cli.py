"""Command line: ``mi-opacorr render [SCENE.xml | VOLUME] [-D name=value ...] [-o out.exr]
[--png out.png]``, ``mi-opacorr info VOLUME``, ``mi-opacorr plans [--forget]`` (the read
planner's measured choices, :mod:`mi_opacorr.planner`), ``mi-opacorr scene VOLUME -o scene.xml`` and
``mi-opacorr sweep EXPERIMENT.toml`` (see :mod:`mi_opacorr.sweep`) and ``mi-opacorr view
VOLUME`` (see :mod:`mi_opacorr.viewer`).

A VOLUME is any file :func:`mi_opacorr.load_volume` reads (``--dims``, ``--dtype``,
``--spacing``, ``--byte-order`` describe raw data); it is rendered framed by a camera in world
units (``--view``, ``--resolution``, ``--perspective``).

The stock ``mitsuba`` executable cannot load a Python plugin, so this entry point sets the
variant, registers ``opacorr``, loads the scene (or the embedded default scene when no file is
given), renders it and writes an EXR with channels R, G, B and ``opacity``. User errors print
one line and exit with status 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import mitsuba as mi
import numpy as np

from . import cpu, planner, scene_volume
from .backend import BackendError
from .bricks import BrickError, render_bricked, render_scene_bricked
from .outputs import write_render
from .registration import set_variant
from .scenefiles import SceneError, load_scene, plugin_message
from .sweep import BACKENDS, SweepError, run
from .timing import timed_render
from .volume_io import Volume, VolumeError, load_volume
from .volume_scenes import (
    DEFAULT_RESOLUTION,
    DEFAULT_VIEW,
    parse_resolution,
    parse_view,
    volume_scene,
    write_scene,
)

DEFAULT_VARIANT = "llvm_ad_rgb"

#: Exit status for user errors (bad arguments, missing files, invalid scene parameters).
EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error in what the user asked for: reported as one line, exit status 2."""


def _parse_defines(defines: list[str], tf: str | None = None) -> dict[str, str]:
    """``-D name=value`` pairs (``--tf`` is ``-D transfer_function=...``)."""
    out = {} if tf is None else {"transfer_function": tf}
    for item in defines:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise UserError(f"-D expects name=value, got {item!r}")
        out[name] = value
    return out


def _set_variant(variant: str) -> None:
    try:
        set_variant(variant)
    except (BackendError, ImportError, AttributeError) as e:
        raise UserError(f"variant {variant!r} unavailable: {e}") from None


def _is_scene_file(target: str | None) -> bool:
    return target is None or target.lower().endswith(".xml")


def _volume(args: argparse.Namespace) -> Volume:
    """The VOLUME argument read with the raw-layout flags."""
    spacing = _numbers("--spacing", args.spacing, float) if args.spacing else None
    dims = _numbers("--dims", args.dims, int) if args.dims else None
    try:
        return load_volume(args.target, format=args.format, dims=dims, dtype=args.dtype,
                           spacing=spacing, byte_order=args.byte_order)
    except VolumeError as e:
        raise UserError(str(e)) from None


def _numbers(flag: str, text: str, kind) -> tuple:
    try:
        values = tuple(kind(v) for v in text.replace("x", ",").split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise UserError(f"{flag} expects 3 numbers X,Y,Z, got {text!r}")
    return values


def _camera(args: argparse.Namespace) -> tuple:
    try:
        parse_view(args.view)
        return args.view, parse_resolution(args.resolution), args.perspective
    except ValueError as e:
        raise UserError(str(e)) from None


def _refuse_framing(args: argparse.Namespace) -> None:
    framing = [f for f in ("view", "resolution", "perspective") if getattr(args, f)]
    if framing:
        raise UserError(f"--{framing[0]} frames a volume file; for a scene file set its "
                        "<default>s with -D")


def _load_target(args: argparse.Namespace, defines: dict):
    """The scene to render: a scene file, the default scene, or one around a volume file."""
    if _is_scene_file(args.target):
        _refuse_framing(args)
        try:
            return load_scene(Path(args.target) if args.target else None, defines)
        except SceneError as e:
            raise UserError(str(e)) from None
    args.view = args.view or DEFAULT_VIEW
    args.resolution = args.resolution or "x".join(map(str, DEFAULT_RESOLUTION))
    view, resolution, fov = _camera(args)
    volume = _volume(args)
    try:
        return mi.load_dict(volume_scene(volume, view, resolution, fov, **defines))
    except (RuntimeError, ValueError) as e:
        raise UserError(f"{args.target}: {plugin_message(e)}") from None


def cmd_render(args: argparse.Namespace) -> int:
    defines = _parse_defines(args.define, args.tf)
    for out in (args.output, args.png):
        if out is not None and not Path(out).resolve().parent.is_dir():
            raise UserError(f"cannot write {out}: directory does not exist")
    _set_variant(args.variant)
    if args.bricks is not None:
        return _render_bricked(args, defines)
    if args.ray_address is not None:
        raise UserError("--ray-address goes with --bricks K (the bricked render's cluster)")
    scene = _load_target(args, defines)
    try:
        image, wall, execute_s, compile_s = timed_render(scene, args.spp or 0)
    except (RuntimeError, ValueError) as e:  # e.g. a nested integrator failing to render
        raise UserError(plugin_message(e)) from None
    summary = (f"rendered {args.target or 'default scene'} [{args.variant}] in {wall:.3f} s "
               f"(kernel compile {compile_s:.3f} s, kernel execution {execute_s:.3f} s)")
    choice = getattr(scene.integrator(), "read_choice", None)
    if choice is not None:  # the opacorr integrator: how it read the grid, and why
        summary += "\n" + planner.describe(choice)
    return _write(args, image, summary)


def _write(args: argparse.Namespace, image, summary: str) -> int:
    """The EXR (and PNG) of a render, then what was done and written."""
    try:
        write_render(image, Path(args.output) if args.output else None,
                     Path(args.png) if args.png else None)
    except (RuntimeError, OSError) as e:
        raise UserError(f"cannot write output: {e}") from None
    print(summary)
    for out in (args.output, args.png):
        if out:
            print(f"wrote {out}")
    return 0


def _render_bricked(args: argparse.Namespace, defines: dict) -> int:
    """``render VOLUME --bricks K``: sort-last on Ray (:mod:`mi_opacorr.bricks`), the same
    EXR/PNG as without ``--bricks``."""
    if args.target is None:
        raise UserError("--bricks renders a volume file or a scene file whose opacorr reads "
                        "one through opacorr_grid, not the default scene")
    if _is_scene_file(args.target):
        return _render_scene_bricked(args, defines)
    args.view = args.view or DEFAULT_VIEW
    args.resolution = args.resolution or "x".join(map(str, DEFAULT_RESOLUTION))
    view, resolution, fov = _camera(args)
    options = {k: v for k, v in (("format", args.format), ("dtype", args.dtype),
                                 ("byte_order", args.byte_order)) if v is not None}
    if args.dims:
        options["dims"] = _numbers("--dims", args.dims, int)
    if args.spacing:
        options["spacing"] = _numbers("--spacing", args.spacing, float)
    start = time.perf_counter()
    try:
        image = render_bricked(args.target, args.bricks, view=view, resolution=resolution,
                               fov=fov, spp=args.spp or 1, ray_address=args.ray_address,
                               load_options=options, **defines)
    except (BrickError, VolumeError) as e:
        raise UserError(str(e)) from None
    except (RuntimeError, ValueError) as e:
        raise UserError(f"{args.target}: {plugin_message(e)}") from None
    return _write(args, image, f"rendered {args.target} [{args.variant}] as {args.bricks} "
                  f"bricks on Ray in {time.perf_counter() - start:.3f} s")


def _render_scene_bricked(args: argparse.Namespace, defines: dict) -> int:
    """``render scene.xml --bricks K``: the scene's volume as slabs on Ray, in the scene."""
    _refuse_framing(args)
    start = time.perf_counter()
    try:
        image = render_scene_bricked(Path(args.target), args.bricks, defines,
                                     spp=args.spp or 0, ray_address=args.ray_address)
    except (BrickError, SceneError, VolumeError) as e:
        raise UserError(str(e)) from None
    except (RuntimeError, ValueError) as e:
        raise UserError(f"{args.target}: {plugin_message(e)}") from None
    return _write(args, image, f"rendered {args.target} [{args.variant}] with its volume as "
                  f"{args.bricks} bricks on Ray in {time.perf_counter() - start:.3f} s")


def cmd_info(args: argparse.Namespace) -> int:
    volume = _volume(args)
    stats = volume.statistics()
    nx, ny, nz = volume.dims
    print(f"{args.target}")
    print(f"  dims       {nx} x {ny} x {nz} (x, y, z), {volume.data.dtype}")
    print(f"  spacing    {_triple(volume.spacing)} (world units per voxel)")
    print(f"  origin     {_triple(volume.origin)} (voxel 0's centre)")
    for k, row in enumerate(("direction", "", "")):
        print(f"  {row:10s} {_triple(volume.direction[k])}")
    print(f"  range      {stats['min']:g} .. {stats['max']:g}")
    print(f"  percentile 1: {stats['p1']:g}, 50: {stats['p50']:g}, 99: {stats['p99']:g}, "
          f"99.9: {stats['p99.9']:g}")
    print(f"  zero       {100 * stats['zero_fraction']:.1f} % of the voxels")
    print(f"  cpu        {cpu.describe()}")
    # the packed grid's words: 8 or 16 bits, other types as float32 bits
    bits = f"uint{min(8 * volume.data.dtype.itemsize, 32)}"
    plans = planner.this_machine_plans(bits, nx * ny * nz)
    if not plans:
        print("  reads      no plan measured on this CPU for a grid like this yet (a render "
              "with read_strategy auto measures one)")
    for problem, entry in plans:
        print(f"  reads      {problem}: {_measured(entry)}")
    return 0


def cmd_plans(args: argparse.Namespace) -> int:
    """The plan cache's entries, one line each (key: CPU, variant, data type, size class,
    transfer, N, and for skipping the correction and empty share), or (``--forget``) the
    cache removed, so that the next render with ``read_strategy`` auto measures again (a
    calibration taken while the machine was busy is otherwise kept; FFTW's
    ``fftw_forget_wisdom`` is the model)."""
    cache = planner.PlanCache()
    entries = cache.load()
    count = f"{len(entries)} plan{'s' * (len(entries) != 1)}"
    if args.forget:
        try:
            cache.path.unlink(missing_ok=True)
        except OSError as error:
            raise UserError(f"could not remove the plan cache {cache.path} ({error}); "
                            "remove it by hand") from None
        print(f"forgot {count} ({cache.path}); the next render with read_strategy auto "
              "measures again")
        return 0
    print(f"{cache.path}: {count}"
          + ("" if entries else " (a render with read_strategy auto measures one)"))
    for key, entry in sorted(entries.items()):
        print(f"  {key}: {_measured(entry)}")
    return 0


def _measured(entry: dict) -> str:
    """A plan cache entry: its choice, when it was measured and its timings, fastest first."""
    timings = ", ".join(f"{name} {ms:.1f} ms" for name, ms in
                        sorted(entry["timings_ms"].items(), key=lambda kv: kv[1]))
    return f"{entry.get('chosen', '?')} (measured {entry.get('date', '')}: {timings})"


def _triple(values) -> str:
    return ", ".join(f"{float(v):.6g}" for v in values)


def cmd_scene(args: argparse.Namespace) -> int:
    defines = _parse_defines(args.define, args.tf)
    args.view = args.view or DEFAULT_VIEW
    args.resolution = args.resolution or "x".join(map(str, DEFAULT_RESOLUTION))
    view, resolution, fov = _camera(args)
    volume = _volume(args)
    read_options = {"format": args.format, "dims": _numbers("--dims", args.dims, int)
                    if args.dims else None, "dtype": args.dtype, "byte_order": args.byte_order}
    try:
        path, source = write_scene(volume, Path(args.output), view, resolution, fov,
                                   read_options, **defines)
    except (VolumeError, ValueError, OSError) as e:
        raise UserError(str(e)) from None
    print(f"wrote {path} (it reads {source} in its own type, {volume.data.dtype})")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    _set_variant(args.variant)
    try:
        folder = run(Path(args.experiment), Path(args.out) if args.out else None,
                     backend=args.backend)
    except SweepError as e:
        raise UserError(str(e)) from None
    print(f"metrics: {folder / 'metrics.csv'}")
    return 0


def _view_target(args: argparse.Namespace) -> tuple[Volume, str, dict, dict]:
    """``(volume, its file, opacorr's parameters, its read options)`` of ``view``'s target: a
    volume file, or the volume a scene file's opacorr reads, placed and parametrized as
    there."""
    if Path(args.target).suffix.lower() != ".xml":
        read = {"format": args.format, "dims": args.dims, "dtype": args.dtype,
                "byte_order": args.byte_order, "spacing": args.spacing}
        return _volume(args), args.target, {}, read
    _set_variant(args.variant)  # Mitsuba's parser reads the scene
    try:
        found = scene_volume.split(Path(args.target), {})
        volume = load_volume(found.path, **found.options)
    except (SceneError, VolumeError) as e:
        raise UserError(str(e)) from None
    read = dict(found.options)
    if found.to_world is not None:
        placed = volume.placed_by(found.to_world)
        # a scale (and a shift, which the framing ignores) is --spacing; a rotation has no flag
        if np.allclose(placed.direction, volume.direction):
            read["spacing"] = tuple(float(v) for v in placed.spacing)
        volume = placed
    return volume, str(found.path), found.parameters, read


def cmd_view(args: argparse.Namespace) -> int:
    """``mi-opacorr view VOLUME``: the URL (with its token) on the first line, then serve
    until Ctrl-C or SIGTERM (:mod:`mi_opacorr.viewer.server`)."""
    import errno
    import webbrowser
    try:
        from .viewer.server import Viewer
    except ImportError as e:
        raise UserError(f"view needs the viewer extra ({e.name} is missing): pip install "
                        f"'mi-opacorr[viewer]' or bash scripts/setup.sh") from None
    volume, volume_file, scene_parameters, read = _view_target(args)  # one line, no server
    try:
        resolution = parse_resolution(args.resolution)
    except ValueError as e:
        raise UserError(str(e)) from None
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port must lie in [0, 65535], got {args.port}")
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"mi-opacorr: warning: listening on {args.host}: anyone who can reach it and "
              f"has the URL's token can use the viewer", file=sys.stderr)
    viewer = Viewer(volume, volume_file, args.host, args.port, resolution, args.variant,
                    parameters=scene_parameters, read_options=read)

    def ready(v):
        print(v.url, flush=True)
        if not args.no_browser:
            webbrowser.open(v.url)

    try:
        viewer.run(on_ready=ready)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise UserError(f"port {args.port} on {args.host} is in use: pass --port 0 for a "
                            f"free one, or another port") from None
        raise
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mi-opacorr", description="Opacity-corrected volume ray casting (Mitsuba 3): render "
        "volume and scene files, inspect volumes, write scene files, run sweeps.")
    sub = parser.add_subparsers(dest="command", required=True)
    render = sub.add_parser("render", help="render a scene file, a volume file or the "
                            "default scene")
    render.add_argument("target", nargs="?", metavar="SCENE.xml|VOLUME",
                        help="Mitsuba XML scene or volume file (default: embedded ML scene)")
    render.add_argument("-D", dest="define", action="append", default=[], metavar="NAME=VALUE",
                        help="a scene file's <default>, or an opacorr parameter for a volume")
    render.add_argument("-o", "--output", default="out.exr", help="EXR output (default out.exr)")
    render.add_argument("--png", help="also write an 8-bit PNG of the intensity")
    render.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant")
    render.add_argument("--spp", type=int, default=None, help="samples per pixel override")
    render.add_argument("--bricks", type=int, default=None, metavar="K",
                        help="render a volume file, or a scene file's volume in its scene, as "
                             "K slabs on Ray (sort-last: the same image; no process holds the "
                             "whole volume)")
    render.add_argument("--ray-address", default=None, metavar="ADDRESS",
                        help="with --bricks: the Ray cluster (default: start a local one)")
    _add_framing(render)
    _add_layout(render)
    render.set_defaults(func=cmd_render)
    info = sub.add_parser("info", help="dims, spacing, placement and values of a volume file")
    info.add_argument("target", metavar="VOLUME")
    _add_layout(info)
    info.set_defaults(func=cmd_info)
    plans = sub.add_parser("plans", help="the read planner's measured choices on this "
                           "machine (--forget: measure again)")
    plans.add_argument("--forget", action="store_true",
                       help="remove the plan cache: the next render measures afresh")
    plans.set_defaults(func=cmd_plans)

    scene = sub.add_parser("scene", help="write a scene file that reads a volume file")
    scene.add_argument("target", metavar="VOLUME")
    scene.add_argument("-o", "--output", required=True, help="scene file to write (.xml)")
    scene.add_argument("-D", dest="define", action="append", default=[], metavar="NAME=VALUE",
                       help="an opacorr parameter's default in the scene")
    _add_framing(scene)
    _add_layout(scene)
    scene.set_defaults(func=cmd_scene)
    view = sub.add_parser("view", help="explore a volume in the browser (a local server)")
    view.add_argument("target", metavar="VOLUME",
                      help="a volume file, or a scene file (the volume its opacorr reads, with "
                           "its parameters)")
    view.add_argument("--port", type=int, default=8765, help="port (0: a free one)")
    view.add_argument("--host", default="127.0.0.1",
                      help="address to listen on (default 127.0.0.1: this machine only)")
    view.add_argument("--no-browser", action="store_true", help="print the URL only")
    view.add_argument("--resolution", default="512", metavar="W[xH]", help="full frame size")
    view.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant")
    _add_layout(view)
    view.set_defaults(func=cmd_view)
    sweep = sub.add_parser("sweep", help="render every cell of an experiment file (TOML)")
    sweep.add_argument("experiment", help="experiment file, see mi_opacorr.sweep")
    sweep.add_argument("--out", help="output folder (default: sweeps/ next to the file)")
    sweep.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant")
    sweep.add_argument("--backend", choices=list(BACKENDS), default=None,
                       help="where cells render (default: the file's sweep.backend, else "
                            "local; ray needs the distributed extra)")
    sweep.set_defaults(func=cmd_sweep)
    return parser


def _add_framing(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tf", default=None, metavar="FILE|PRESET",
                        help="transfer function: a ParaView .json file or a preset (ramp, "
                             "window, bone, soft_tissue)")
    parser.add_argument("--view", default=None, help="+x|-x|+y|-y|+z|-z|iso|AZIMUTH,ELEVATION "
                        f"(direction the camera looks; default {DEFAULT_VIEW})")
    parser.add_argument("--resolution", default=None, metavar="W[xH]",
                        help=f"image size (default {DEFAULT_RESOLUTION[0]})")
    parser.add_argument("--perspective", type=float, default=None, metavar="FOV",
                        help="perspective camera with this field of view in degrees "
                             "(default: orthographic)")


def _add_layout(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", default=None, help="volume format, if not the extension's")
    parser.add_argument("--dims", default=None, metavar="X,Y,Z", help="raw data: dimensions")
    parser.add_argument("--dtype", default=None, help="raw data: e.g. uint8, uint16, float32")
    parser.add_argument("--byte-order", default=None, choices=["little", "big"],
                        help="raw data: byte order (default little)")
    parser.add_argument("--spacing", default=None, metavar="X,Y,Z",
                        help="voxel size in world units (overrides the file's)")


def _glue_view_values(argv: list[str]) -> list[str]:
    """``--view -x`` as ``--view=-x``: argparse would take ``-x`` for an option."""
    out, i = [], 0
    while i < len(argv):
        if argv[i] == "--view" and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"--view={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(_glue_view_values(argv))
    try:
        return args.func(args)
    except UserError as e:
        print(f"mi-opacorr: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
