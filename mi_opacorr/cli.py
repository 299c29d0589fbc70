"""Command line: ``mi-opacorr render [SCENE.xml] [-D name=value ...] [-o out.exr] [--png out.png]``
and ``mi-opacorr sweep EXPERIMENT.toml`` (see :mod:`mi_opacorr.sweep`).

The stock ``mitsuba`` executable cannot load a Python plugin, so this entry point sets the
variant, registers ``opacorr``, loads the scene (or the embedded default scene when no file is
given), renders it and writes an EXR with channels R, G, B and ``opacity``. User errors print
one line and exit with status 2; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .backend import BackendError
from .outputs import write_render
from .registration import set_variant
from .scenefiles import SceneError, load_scene, plugin_message
from .sweep import BACKENDS, SweepError, run
from .timing import timed_render

DEFAULT_VARIANT = "llvm_ad_rgb"

#: Exit status for user errors (bad arguments, missing files, invalid scene parameters).
EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error in what the user asked for: reported as one line, exit status 2."""


def _parse_defines(defines: list[str]) -> dict[str, str]:
    out = {}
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


def cmd_render(args: argparse.Namespace) -> int:
    defines = _parse_defines(args.define)
    for out in (args.output, args.png):
        if out is not None and not Path(out).resolve().parent.is_dir():
            raise UserError(f"cannot write {out}: directory does not exist")
    _set_variant(args.variant)
    try:
        scene = load_scene(Path(args.scene) if args.scene else None, defines)
    except SceneError as e:
        raise UserError(str(e)) from None
    try:
        image, wall, execute_s, compile_s = timed_render(scene, args.spp or 0)
    except (RuntimeError, ValueError) as e:  # e.g. a shaded scene lit by an unsupported emitter
        raise UserError(plugin_message(e)) from None
    try:
        write_render(image, Path(args.output) if args.output else None,
                     Path(args.png) if args.png else None)
    except (RuntimeError, OSError) as e:
        raise UserError(f"cannot write output: {e}") from None
    print(f"rendered {args.scene or 'default scene'} [{args.variant}] in {wall:.3f} s "
          f"(kernel compile {compile_s:.3f} s, kernel execution {execute_s:.3f} s)")
    for out in (args.output, args.png):
        if out:
            print(f"wrote {out}")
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mi-opacorr", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    render = sub.add_parser("render", help="render a scene file (or the default scene)")
    render.add_argument("scene", nargs="?", help="Mitsuba XML scene (default: embedded ML scene)")
    render.add_argument("-D", dest="define", action="append", default=[], metavar="NAME=VALUE",
                        help="set a scene parameter declared with <default name=...>")
    render.add_argument("-o", "--output", default="out.exr", help="EXR output (default out.exr)")
    render.add_argument("--png", help="also write an 8-bit PNG of the intensity")
    render.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant")
    render.add_argument("--spp", type=int, default=None, help="samples per pixel override")
    render.set_defaults(func=cmd_render)
    sweep = sub.add_parser("sweep", help="render every cell of an experiment file (TOML)")
    sweep.add_argument("experiment", help="experiment file, see mi_opacorr.sweep")
    sweep.add_argument("--out", help="output folder (default: sweeps/ next to the file)")
    sweep.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant")
    sweep.add_argument("--backend", choices=list(BACKENDS), default=None,
                       help="where cells render (default: the file's sweep.backend, else "
                            "local; ray needs the distributed extra)")
    sweep.set_defaults(func=cmd_sweep)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UserError as e:
        print(f"mi-opacorr: error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())
