"""How renders are timed, one rule for the CLI, sweeps and scripts: wall time of one
``mi.render`` evaluated to completion, and from Dr.Jit's kernel history the JIT kernels'
execution time and their compile time (code generation + backend), kept apart."""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

#: The label of the primal ray-march loop (:func:`mi_opacorr.march.primal`) as Dr.Jit
#: writes it into a kernel's IR.
MARCH_LOOP = "Symbolic loop: opacorr"


def kernel_ir(kernel: dict) -> str:
    """A kernel-history entry's IR as text."""
    return kernel["ir"] if isinstance(kernel["ir"], str) else kernel["ir"].getvalue()


def march_kernels(history: list[dict], size: int) -> list[dict]:
    """The kernels of a render's ``dr.kernel_history()`` that march its ``size`` rays (the
    tiled ray order launches the camera rays in a kernel of their own first)."""
    return [k for k in history if k["type"] == dr.KernelType.JIT and k["size"] == size
            and MARCH_LOOP in kernel_ir(k)]


def kernel_times() -> tuple[float, float]:
    """``(execution s, compile s)`` of the JIT kernels in the kernel history since it was
    last read (``dr.JitFlag.KernelHistory`` must be on)."""
    execute = compile_ = 0.0
    for k in dr.kernel_history():
        if k["type"] == dr.KernelType.JIT:
            execute += k["execution_time"] / 1e3
            compile_ += (k.get("codegen_time", 0.0) + k.get("backend_time", 0.0)) / 1e3
    return execute, compile_


def timed_render(scene, spp: int = 0) -> tuple[np.ndarray, float, float, float]:
    """One ``mi.render`` evaluated to completion: ``(image, wall s, kernel execution s,
    kernel compile s)``."""
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()  # clear
        start = time.perf_counter()
        image = mi.render(scene, spp=spp)
        dr.eval(image)
        dr.sync_thread()
        wall = time.perf_counter() - start
        execute, compile_ = kernel_times()
    return np.asarray(image), wall, execute, compile_


def time_interleaved(scenes: dict, repeats: int, spp: dict | None = None) -> dict:
    """Warm timings of several scenes side by side: each is rendered once to compile (its
    first-render and compile times kept apart), then all are rendered round-robin
    ``repeats`` times so machine noise hits them alike. ``spp`` optionally gives samples per
    pixel per key (default: the scene's). Returns per key the image and the lists of wall and
    kernel times, plus ``first``, ``compile`` and ``median`` (of the wall times) seconds."""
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
