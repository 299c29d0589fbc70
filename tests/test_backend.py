"""The LLVM guard: a missing or too-old libLLVM raises BackendError, the process never aborts.

Each case runs in a fresh interpreter, because Dr.Jit picks its libLLVM once per process.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

LIBDIR = Path("/usr/lib/x86_64-linux-gnu")

SNIPPETS = {
    "set_variant": "import mi_opacorr; mi_opacorr.set_variant('llvm_ad_rgb')",
    # A user who sets the variant through Mitsuba first: importing the package registers
    # for that variant and must stop before any kernel runs.
    "mitsuba_first": "import mitsuba as mi; mi.set_variant('llvm_ad_rgb'); import mi_opacorr",
}


def run_with_llvm(library: str, snippet: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=library)
    code = (
        "import sys\n"
        "try:\n"
        f"    {snippet}\n"
        "except Exception as e:\n"
        "    print(type(e).__name__ + ': ' + str(e)); sys.exit(3)\n"
        "import drjit as dr, mitsuba as mi\n"
        "print(dr.sum(dr.arange(mi.Float, 10))[0])\n"
    )
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("snippet", sorted(SNIPPETS))
@pytest.mark.parametrize(
    ("library", "message"),
    [
        ("libLLVM-15.so", r"libLLVM 15.0"),  # would abort in the JIT ("Cannot select")
        ("libLLVM-14.so", r"unavailable"),   # Dr.Jit refuses it
        ("/nonexistent/libLLVM.so", r"unavailable"),
    ],
)
def test_old_or_missing_llvm_raises_clear_error(library, message, snippet):
    path = library if library.startswith("/") else str(LIBDIR / library)
    if not library.startswith("/nonexistent") and not Path(path).exists():
        pytest.skip(f"{path} is not installed here")
    result = run_with_llvm(path, SNIPPETS[snippet])
    # 3: a Python exception was raised and caught (an abort would give -6 / 134)
    assert result.returncode == 3, (result.returncode, result.stdout, result.stderr[-2000:])
    if snippet == "mitsuba_first" and "BackendError" not in result.stdout:
        # Without a usable backend Mitsuba's own set_variant raises first (ImportError naming
        # DRJIT_LIBLLVM_PATH); only LLVM 15 gets as far as our guard.
        assert "ImportError" in result.stdout and "DRJIT_LIBLLVM_PATH" in result.stdout
        return
    assert "BackendError" in result.stdout
    assert "libllvm19" in result.stdout  # says how to fix it
    assert re.search(message, result.stdout), result.stdout


def test_new_llvm_works():
    path = LIBDIR / "libLLVM-19.so"
    if not path.exists():
        pytest.skip(f"{path} is not installed here")
    result = run_with_llvm(str(path), SNIPPETS["set_variant"])
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.strip().endswith("45.0")


def test_a_missing_llvm_backend_fails_the_suite_and_cuda_skips(monkeypatch):
    """conftest: an unavailable LLVM variant fails a test (CI must not pass by skipping);
    CUDA, absent where there is no GPU, skips."""
    import conftest
    monkeypatch.setattr(conftest, "variant_available", lambda v: (False, f"{v} broken here"))
    with pytest.raises(pytest.fail.Exception, match="llvm_ad_rgb broken here"):
        conftest.require_variant("llvm_ad_rgb")
    with pytest.raises(pytest.skip.Exception, match="cuda_ad_rgb broken here"):
        conftest.require_variant("cuda_ad_rgb")
