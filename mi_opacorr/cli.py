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
import time
from pathlib import Path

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


def _convert(value: str):
    """String from -D to int/float/bool/str, for the Python-built default scene."""
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    if value.lower() in ("true", "false"):
        return value.lower() == "true"
    return value


def _load_scene(mi, scene: str | None, defines: dict[str, str]):
    from .scenes import DEFAULT_SCENE_PARAMETERS, default_scene

    if scene is None:
        keys = set(DEFAULT_SCENE_PARAMETERS)
        unknown = sorted(set(defines) - keys)
        if unknown:
            raise UserError(f"the default scene has no parameter {unknown[0]!r}; "
                            f"parameters: {', '.join(sorted(keys))}")
        return mi.load_dict(default_scene(**{k: _convert(v) for k, v in defines.items()}))
    path = Path(scene)
    if not path.is_file():
        raise UserError(f"scene file not found: {scene}")
    declared = scene_defaults(path)
    unknown = sorted(set(defines) - set(declared))
    if unknown:
        raise UserError(f"{path.name} declares no parameter {unknown[0]!r} (-D needs a "
                        f"<default name=...>); declared: {', '.join(declared) or 'none'}")
    return mi.load_file(str(path), **defines)


def scene_defaults(path: Path) -> list[str]:
    """Names of the ``<default name="..." value="..."/>`` parameters a scene file declares."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise UserError(f"{path}: not a valid XML scene ({e})") from None
    return [d.get("name") for d in root.iter("default") if d.get("name")]


def one_line(message: str) -> str:
    """One line from a Mitsuba loader error: the plugin's own message where Mitsuba embeds a
    Python traceback (its last line, without the exception class), else all lines joined
    (Mitsuba's own messages continue on indented lines)."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    if "Traceback" in message and lines:
        last = lines[-1]
        return last.split(": ", 1)[1] if last.split(":", 1)[0].endswith("Error") else last
    return " ".join(lines)


def plugin_message(error: BaseException) -> str:
    """The plugin's own message from an exception chain (``mi.render`` wraps errors raised
    inside the integrator), else the outer message on one line."""
    seen = error
    while seen is not None:
        if str(seen).startswith("opacorr:"):
            return str(seen)
        seen = seen.__cause__ or seen.__context__
    return one_line(str(error)) or repr(error)


def _kernel_times(dr) -> tuple[float, float]:
    """(compile, execution) seconds of the kernels launched since the last call."""
    compile_ms = execute_ms = 0.0
    for entry in dr.kernel_history():
        compile_ms += entry.get("codegen_time", 0.0) + entry.get("backend_time", 0.0)
        execute_ms += entry.get("execution_time", 0.0)
    return compile_ms / 1e3, execute_ms / 1e3


def write_outputs(mi, image, exr: Path | None, png: Path | None) -> None:
    """EXR with R, G, B, opacity (float32); PNG of the intensity, linear (no sRGB curve:
    pixel values are the composited intensity the paper compares), clamped to [0, 1]."""
    import numpy as np

    from .experiment import write_exr, write_png

    array = np.asarray(image, np.float32)
    if exr is not None:
        names = ["R", "G", "B", "opacity"][: array.shape[-1]]
        write_exr(exr, {n: array[..., i] for i, n in enumerate(names)})
    if png is not None:
        write_png(png, array[..., :3])


def cmd_render(args: argparse.Namespace) -> int:
    import drjit as dr
    import mitsuba as mi

    import mi_opacorr

    defines = _parse_defines(args.define)
    for out in (args.output, args.png):
        if out is not None and not Path(out).resolve().parent.is_dir():
            raise UserError(f"cannot write {out}: directory does not exist")
    try:
        mi_opacorr.set_variant(args.variant)
    except (mi_opacorr.BackendError, ImportError, AttributeError) as e:
        raise UserError(f"variant {args.variant!r} unavailable: {e}") from None
    try:
        scene = _load_scene(mi, args.scene, defines)
    except (RuntimeError, ValueError) as e:
        raise UserError(one_line(str(e)) or repr(e)) from None

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()  # clear
    start = time.perf_counter()
    try:
        image = mi.render(scene, spp=args.spp or 0)
    except (RuntimeError, ValueError) as e:  # e.g. a shaded scene lit by an unsupported emitter
        raise UserError(plugin_message(e)) from None
    dr.eval(image)
    dr.sync_thread()
    wall = time.perf_counter() - start
    compile_s, execute_s = _kernel_times(dr)
    try:
        write_outputs(mi, image, Path(args.output) if args.output else None,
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
    import mi_opacorr

    from .sweep import SweepError, run

    try:
        mi_opacorr.set_variant(args.variant)
    except (mi_opacorr.BackendError, ImportError, AttributeError) as e:
        raise UserError(f"variant {args.variant!r} unavailable: {e}") from None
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
    sweep.add_argument("--backend", choices=["local", "ray"], default=None,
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
