"""Detect a usable Dr.Jit LLVM backend before the first kernel is compiled.

Dr.Jit's LLVM backend loads ``libLLVM`` at run time. Debian 12 ships LLVM 14 and 15: with 14
the backend refuses to start, and with 15 the JIT *aborts the whole process* ("LLVM ERROR:
Cannot select: fminimum") on AVX-512 CPUs, which Python cannot catch. Querying the located
version is safe (no kernel is compiled), so we check it first and raise a clear error instead.
"""

from __future__ import annotations

import drjit as dr

#: Oldest libLLVM with which the Dr.Jit 1.5 LLVM backend compiles our kernels without
#: aborting (LLVM 15 aborts on AVX-512 CPUs, see the module docstring).
MIN_LLVM_VERSION = (16, 0, 0)

LLVM_FIX = (
    "Install a newer LLVM, e.g. on Debian 12 as root: `apt-get install -y libllvm19` "
    "(Dr.Jit then finds /usr/lib/x86_64-linux-gnu/libLLVM-19.so by itself), or point the "
    "environment variable DRJIT_LIBLLVM_PATH at a libLLVM-<16 or newer>.so file."
)


class BackendError(RuntimeError):
    """The Dr.Jit backend a variant needs is missing or unusable."""


def llvm_version() -> tuple[int, int, int] | None:
    """Version of the libLLVM that Dr.Jit located, or ``None`` when none was found."""
    if not dr.has_backend(dr.JitBackend.LLVM):
        return None
    return tuple(dr.detail.llvm_version())


def check_variant_backend(variant: str | None) -> None:
    """Raise :class:`BackendError` when ``variant`` needs an LLVM that is missing or too old.

    Only ``llvm_*`` variants are checked; ``scalar_*`` need no JIT and ``cuda_*`` variants are
    checked by Dr.Jit itself (it raises a Python exception when no GPU is present).
    """
    if variant is None or not variant.startswith("llvm_"):
        return
    version = llvm_version()
    if version is None:
        raise BackendError(
            f"variant {variant!r} needs Dr.Jit's LLVM backend, which is unavailable: no libLLVM "
            "was found, or only one older than 15 (which Dr.Jit refuses). "
            + LLVM_FIX
        )
    if version < MIN_LLVM_VERSION:
        found = ".".join(map(str, version))
        raise BackendError(
            f"variant {variant!r}: Dr.Jit located libLLVM {found}, which is too old "
            f"(need >= {MIN_LLVM_VERSION[0]}; LLVM 15 aborts the process inside the JIT). "
            + LLVM_FIX
        )
