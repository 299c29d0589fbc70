"""Everything written to disk: EXR and PNG images, CSV tables, JSON sidecars with machine
facts, and image panels for figures.

EXR keeps the linear float32 channels (R, G, B, opacity); PNG is 8-bit, clamped to [0, 1] and
sRGB-encoded (so a linear render looks as it should on a screen).
"""

from __future__ import annotations

import csv
import json
import platform
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import OpenEXR

from . import provenance
from .backend import llvm_version
from .cpu import cpu_facts

#: Repository root (scripts write to ROOT / "figures" by default).
ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "figures"

#: Channel names of a render, in ``mi.render``'s order.
RENDER_CHANNELS = ("R", "G", "B", "opacity")


def machine_info() -> dict:
    """CPU (model, vendor, LLVM target, vector lanes: :mod:`~mi_opacorr.cpu`), core count,
    Python/Mitsuba/Dr.Jit/LLVM versions and the active variant."""
    facts = cpu_facts()
    llvm = llvm_version()
    return {
        "cpu": facts["model"],
        "cpu_vendor": facts["vendor"],
        "llvm_target": facts["llvm_target"],
        "vector_lanes": facts["vector_lanes"],
        "cores": facts["cores"],
        "python": platform.python_version(),
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "llvm": ".".join(map(str, llvm)) if llvm else None,
        "variant": mi.variant(),
        "date": time.strftime("%Y-%m-%d"),
    }


def write_csv(path: Path, rows: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def write_sidecar(path: Path, wall_time: float, **info) -> Path:
    """JSON next to a figure: machine facts, wall time, the code that ran
    (:func:`mi_opacorr.provenance.record`) and whatever the script adds."""
    data = {"machine": machine_info(), "wall_time_s": round(wall_time, 3),
            "provenance": provenance.record(), **info}
    path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    return path


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear intensities in [0, 1] (clamped) -> sRGB-encoded values in [0, 1] (IEC 61966-2-1:
    linear below 0.0031308, a 1/2.4 power above)."""
    x = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)


def write_png(path: Path, image: np.ndarray, srgb: bool = True) -> Path:
    """8-bit PNG of a gray or RGB image in [0, 1], clamped; sRGB-encoded (``srgb=False``:
    the linear values, e.g. for error maps that are read as numbers)."""
    image = np.clip(np.asarray(image, np.float32), 0.0, 1.0)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    bitmap = mi.Bitmap(np.ascontiguousarray(image[..., :3]), mi.Bitmap.PixelFormat.RGB)
    bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=srgb).write(
        str(path))
    return path


def write_exr(path: Path, channels: dict[str, np.ndarray]) -> Path:
    """Float32 EXR with the named single-channel images."""
    data = {name: np.ascontiguousarray(np.asarray(v, np.float32)) for name, v in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, data) as f:
        f.write(str(path))
    return path


def read_exr_channel(path: Path, name: str) -> np.ndarray:
    """One channel of an EXR file as float64 (R of an RGB image is ``name="R"``)."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        channels = f.channels()
        if name not in channels:
            raise ValueError(f"{path}: no channel {name!r} (has {', '.join(channels)})")
        return np.asarray(channels[name].pixels, np.float64)


def write_render(image, exr: Path | None, png: Path | None = None) -> None:
    """A render as an EXR with R, G, B, opacity (float32, linear: the composited intensity
    the paper compares) and optionally an sRGB-encoded PNG of its colour."""
    array = np.asarray(image, np.float32)
    if exr is not None:
        names = RENDER_CHANNELS[: array.shape[-1]]
        write_exr(exr, {n: array[..., i] for i, n in enumerate(names)})
    if png is not None:
        write_png(png, array[..., :3])
