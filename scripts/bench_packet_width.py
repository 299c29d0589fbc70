"""The LLVM target and the packet width: what Dr.Jit's code generation settings buy on this CPU.

Dr.Jit's LLVM backend compiles every kernel for the host CPU (its LLVM target, e.g.
``znver3``) with one packet width (the vector lanes: 8 with AVX2, 16 with AVX-512). Neither
is exposed in Python; Dr.Jit core's C entry point ``jit_llvm_set_target(cpu, features,
width)`` sets both for the kernels compiled after it (a kernel's IR names its target and
width, so each setting compiles and caches kernels of its own). This script renders the
same scenes under three settings, side by side in one process: ``native`` (the host's
target and width, what every render uses), ``wide`` (the host's target, twice the lanes:
LLVM splits each operation into two of the host's vectors, twice the work in flight a
packet beside twice the registers) and ``other`` (the native width under another LLVM
target of the same instruction set: ``skylake-avx512`` on a CPU with AVX-512, else
``skylake``: another scheduling model), on the user's path (``load_volume``, the packed
grid, the planner's read strategy, chosen once under the native setting): the CTs of
``../shared/data`` under their ``window`` preset, gray and shaded, lacroute, N = 1, 2, 5,
views -z, +x and 30,20, 512^2, warm medians of ``--repeats`` interleaved renders (the first
render of each setting, its JIT compile, apart). ``identical``: the setting's image equals
the native one bit for bit (``max_difference`` where it does not).

Outputs: figures/bench_packet_width{suffix}.{csv,json}.

Usage: python scripts/bench_packet_width.py [--repeats 5] [--suffix _zen3]
"""

from __future__ import annotations

import contextlib
import ctypes
import statistics
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
from bench_skip_branch import RESOLUTION, configure, measure_each

from mi_opacorr import cpu, harness
from mi_opacorr.timing import timed_render
from mi_opacorr.volume_scenes import volume_scene

NAME = "bench_packet_width"
#: Dr.Jit core's C entry points for the LLVM target (not exposed in Python; C++ symbols).
TARGET_SYMBOLS = {"cpu": "_Z19jit_llvm_target_cpuv",
                  "features": "_Z24jit_llvm_target_featuresv",
                  "width": "_Z21jit_llvm_vector_widthv",
                  "set": "_Z19jit_llvm_set_targetPKcS0_j"}
SETTINGS = ("native", "wide", "other")


class LlvmTarget:
    """Dr.Jit's LLVM target through its core library: the host's setting at construction,
    and :meth:`using` to compile and run under another."""

    def __init__(self) -> None:
        core = ctypes.CDLL(str(Path(dr.__file__).parent / "libdrjit-core.so"))
        self._get = {key: getattr(core, TARGET_SYMBOLS[key])
                     for key in ("cpu", "features", "width")}
        self._get["cpu"].restype = self._get["features"].restype = ctypes.c_char_p
        self._get["width"].restype = ctypes.c_uint32
        self._set = getattr(core, TARGET_SYMBOLS["set"])
        self._set.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
        self.native = tuple(self._get[key]() for key in ("cpu", "features", "width"))

    def settings(self) -> dict:
        """``{setting: (cpu, features, width)}`` for :data:`SETTINGS`."""
        target, features, width = self.native
        other = b"skylake-avx512" if b"+avx512f" in (features or b"") else b"skylake"
        return {"native": self.native, "wide": (target, features, 2 * width),
                "other": (other, features, width)}

    @contextlib.contextmanager
    def using(self, setting: tuple):
        self._set(*setting)
        try:
            yield
        finally:
            self._set(*self.native)


def measure(llvm: LlvmTarget, kind: str, volume, transfer: str, n: int, view: str,
            repeats: int) -> dict:
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, transfer=transfer,
                                      correction="lacroute", oversampling=n,
                                      transfer_function="window"))
    settings = llvm.settings()
    images, first, walls = {}, {}, {name: [] for name in settings}
    for name, setting in settings.items():  # each setting's first render compiles
        with llvm.using(setting):
            images[name], first[name], _, _ = timed_render(scene)
    for _ in range(repeats):
        for name, setting in settings.items():
            with llvm.using(setting):
                walls[name].append(timed_render(scene)[1])
    ms = {name: 1e3 * statistics.median(walls[name]) for name in settings}
    row = {"data": kind, "dims": "x".join(map(str, volume.dims)), "transfer": transfer,
           "oversampling": n, "view": view,
           **{f"{name}_ms": f"{ms[name]:.1f}" for name in settings},
           **{f"native_over_{name}": f"{ms['native'] / ms[name]:.3f}"
              for name in SETTINGS[1:]},
           **{f"{name}_first_ms": f"{1e3 * first[name]:.0f}" for name in settings}}
    for name in SETTINGS[1:]:
        row[f"{name}_identical"] = bool(np.array_equal(images[name], images["native"]))
        row[f"{name}_max_difference"] = \
            f"{float(np.abs(images[name] - images['native']).max()):.1e}"
    return {**row, "other_target": settings["other"][0].decode(), "wide_lanes": 2 * llvm.native[2],
            "read_strategy": scene.integrator().read_choice["strategy"],
            "repeats": repeats, "cpu": cpu.describe()}


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    llvm = LlvmTarget()
    rows = measure_each(lambda *configuration: measure(llvm, *configuration,
                                                       run.args.repeats))
    run.finish(rows, suffix=run.args.suffix, resolution=list(RESOLUTION),
               native_target=llvm.native[0].decode(), native_lanes=llvm.native[2],
               timing="mi_opacorr.timing, warm, the settings round-robin")


if __name__ == "__main__":
    main()
