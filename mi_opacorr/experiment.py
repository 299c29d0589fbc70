"""Small helpers shared by the scripts in scripts/: machine facts, CSV/JSON/PNG/EXR output.

Each figure script writes ``figures/<name>.png`` with its data beside it
(``<name>.csv``) and a JSON sidecar (versions, variant, machine, wall time).
"""

from __future__ import annotations

import csv
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

#: Repository root (scripts write to ROOT / "figures" by default).
ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "figures"


def machine_info() -> dict:
    """CPU, core count, Python/Mitsuba/Dr.Jit/LLVM versions and the active variant."""
    import drjit as dr
    import mitsuba as mi

    from .backend import llvm_version

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    llvm = llvm_version()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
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
    """JSON next to a figure: machine facts, wall time and whatever the script adds."""
    data = {"machine": machine_info(), "wall_time_s": round(wall_time, 3), **info}
    path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    return path


def write_png(path: Path, image: np.ndarray) -> Path:
    """8-bit PNG of a gray or RGB image in [0, 1], linear (no sRGB curve), clamped."""
    import mitsuba as mi

    image = np.clip(np.asarray(image, np.float32), 0.0, 1.0)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=-1)
    bitmap = mi.Bitmap(np.ascontiguousarray(image[..., :3]), mi.Bitmap.PixelFormat.RGB)
    bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=False).write(
        str(path))
    return path


def write_exr(path: Path, channels: dict[str, np.ndarray]) -> Path:
    """Float32 EXR with the named single-channel images."""
    import OpenEXR

    data = {name: np.ascontiguousarray(np.asarray(v, np.float32)) for name, v in channels.items()}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, data) as f:
        f.write(str(path))
    return path


def read_exr_channel(path: Path, name: str) -> np.ndarray:
    """One channel of an EXR file as float64 (R of an RGB image is ``name="R"``)."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        channels = f.channels()
        if name not in channels:
            raise ValueError(f"{path}: no channel {name!r} (has {', '.join(channels)})")
        return np.asarray(channels[name].pixels, np.float64)


def panel(images: list[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images side by side with a white gap."""
    h = max(im.shape[0] for im in images)
    parts = []
    for k, im in enumerate(images):
        if k:
            parts.append(np.ones((h, gap) + im.shape[2:], np.float32))
        parts.append(np.asarray(im, np.float32))
    return np.concatenate(parts, axis=1)


def timed_render(scene, spp: int = 0) -> tuple[np.ndarray, float, float, float]:
    """One ``mi.render`` evaluated to completion: ``(image, wall s, kernel execution s,
    kernel compile s)``, the kernel times from Dr.Jit's kernel history (enable
    ``dr.JitFlag.KernelHistory`` around the calls)."""
    import drjit as dr
    import mitsuba as mi

    dr.kernel_history()  # clear
    start = time.perf_counter()
    image = mi.render(scene, spp=spp)
    dr.eval(image)
    dr.sync_thread()
    wall = time.perf_counter() - start
    execute = compile_ = 0.0
    for k in dr.kernel_history():
        if k["type"] == dr.KernelType.JIT:
            execute += k["execution_time"] / 1e3
            compile_ += (k.get("codegen_time", 0.0) + k.get("backend_time", 0.0)) / 1e3
    return np.asarray(image), wall, execute, compile_


def time_interleaved(scenes: dict, repeats: int, spp: dict | None = None) -> dict:
    """Warm timings of several scenes side by side: each is rendered once to compile (its
    first-render and compile times kept apart), then all are rendered round-robin
    ``repeats`` times so machine noise hits them alike. ``spp`` optionally gives samples per
    pixel per key (default: the scene's). Returns per key the image and the lists of wall and
    kernel times, plus ``first`` and ``compile`` seconds."""
    import statistics

    spp = spp or {}
    out = {}
    for key, scene in scenes.items():
        image, wall, _, compile_ = timed_render(scene, spp.get(key, 0))
        out[key] = {"image": image, "first": wall, "compile": compile_, "wall": [],
                    "kernel": []}
    for _ in range(repeats):
        for key, scene in scenes.items():
            _, wall, execute, _ = timed_render(scene, spp.get(key, 0))
            out[key]["wall"].append(wall)
            out[key]["kernel"].append(execute)
    for entry in out.values():
        entry["median"] = statistics.median(entry["wall"])
    return out
