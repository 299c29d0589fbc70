"""What CPU renders: its model, vendor, the LLVM target Dr.Jit compiles for, the vector width
and the core count. The planner keys its cache on these (a choice measured on one CPU is not
taken on another) and every benchmark row records them.

Nothing here imports Mitsuba or Dr.Jit: the facts come from ``/proc/cpuinfo`` and from
libLLVM itself (``LLVMGetHostCPUName``, the call Dr.Jit's LLVM backend makes to pick its
target), so they can be read before a variant is set.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os
import platform
from pathlib import Path

#: Where Debian and most distributions put libLLVM (Dr.Jit's own search looks there too).
LIBLLVM_GLOBS = ("/usr/lib/*/libLLVM-[1-9][0-9].so", "/usr/lib/libLLVM-[1-9][0-9].so",
                 "/usr/lib/*/libLLVM.so.[1-9][0-9]*")

#: float32 lanes of one vector register, by the widest vector extension the CPU reports
#: (Dr.Jit's LLVM backend packets: 16 with AVX-512, 8 with AVX2, 4 with SSE / NEON).
VECTOR_LANES = (("avx512f", 16), ("avx2", 8), ("avx", 8), ("sse4_2", 4), ("asimd", 4))


@functools.lru_cache(maxsize=1)
def cpu_facts() -> dict:
    """``{model, vendor, llvm_target, vector_lanes, cores, last_level_cache}`` of this
    machine (empty strings where a fact cannot be read; never raises)."""
    fields = _cpuinfo()
    flags = set(fields.get("flags", fields.get("Features", "")).split())
    lanes = next((n for flag, n in VECTOR_LANES if flag in flags), 1)
    return {
        "model": fields.get("model name", "") or platform.processor(),
        "vendor": fields.get("vendor_id", ""),
        "llvm_target": llvm_host_cpu(),
        "vector_lanes": lanes,
        "cores": os.cpu_count() or 1,
        "last_level_cache": last_level_cache_bytes(),
    }


def describe(facts: dict | None = None) -> str:
    """One line: ``AMD EPYC (AuthenticAMD, LLVM znver5, 16 lanes, 2 cores)``."""
    f = facts or cpu_facts()
    return (f"{f['model'] or 'unknown CPU'} ({f['vendor'] or 'unknown vendor'}, LLVM "
            f"{f['llvm_target'] or 'unknown'}, {f['vector_lanes']} lanes, {f['cores']} cores)")


#: Assumed where sysfs does not say: a server CPU's L3 of this decade (32 MiB).
DEFAULT_LAST_LEVEL_CACHE = 32 * 2**20


def last_level_cache_bytes() -> int:
    """Bytes of the largest data cache CPU 0 reports (Linux sysfs; else
    :data:`DEFAULT_LAST_LEVEL_CACHE`)."""
    sizes = []
    for index in glob.glob("/sys/devices/system/cpu/cpu0/cache/index*"):
        try:
            kind = Path(index, "type").read_text().strip()
            text = Path(index, "size").read_text().strip()
        except OSError:
            continue
        if kind == "Instruction" or not text:
            continue
        scale = {"K": 2**10, "M": 2**20, "G": 2**30}.get(text[-1], 1)
        digits = text[:-1] if text[-1] in "KMG" else text
        if digits.isdigit():
            sizes.append(int(digits) * scale)
    return max(sizes, default=DEFAULT_LAST_LEVEL_CACHE)


def _cpuinfo() -> dict:
    """The first processor's fields of ``/proc/cpuinfo`` (Linux; empty elsewhere)."""
    fields = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return fields
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break  # the first processor is enough: they are alike
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


@functools.lru_cache(maxsize=1)
def llvm_host_cpu() -> str:
    """libLLVM's name for this CPU (``znver5``, ``skylake-avx512``, ...): the target Dr.Jit's
    LLVM backend compiles for unless told otherwise; '' where no libLLVM can be loaded."""
    candidates = [os.environ.get("DRJIT_LIBLLVM_PATH", "")]
    for pattern in LIBLLVM_GLOBS:
        candidates += sorted(glob.glob(pattern), reverse=True)  # the newest first
    for path in filter(None, candidates):
        try:
            lib = ctypes.CDLL(path)
            lib.LLVMGetHostCPUName.restype = ctypes.c_void_p
            pointer = lib.LLVMGetHostCPUName()
        except (OSError, AttributeError):
            continue
        if not pointer:
            continue
        name = ctypes.string_at(pointer).decode(errors="replace")
        try:  # the string is LLVM's to free
            lib.LLVMDisposeMessage(ctypes.c_void_p(pointer))
        except AttributeError:
            pass
        return name
    return ""
