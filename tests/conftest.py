"""Shared fixtures: variants (skipped with a reason when unavailable), a seeded RNG, grid
files. Helpers that tests import are in ``helpers.py``."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

import mi_opacorr
from mi_opacorr.volumes import write_vol

JIT_VARIANTS = ["llvm_ad_rgb", "cuda_ad_rgb"]


def variant_available(variant: str) -> tuple[bool, str]:
    if variant not in mi.variants():
        return False, f"Mitsuba was built without {variant}"
    try:
        mi_opacorr.set_variant(variant)
    except (mi_opacorr.BackendError, ImportError, AttributeError, RuntimeError) as e:
        return False, f"{variant} unavailable here: {str(e).splitlines()[0]}"
    return True, ""


#: Variants whose absence skips a test (a machine without a GPU); any other variant missing
#: fails it: a machine whose LLVM backend does not load must not pass by skipping.
OPTIONAL_VARIANT_PREFIXES = ("cuda",)


def require_variant(variant: str) -> str:
    """Activate ``variant``; where it is unavailable, skip a CUDA test with the reason and
    fail any other."""
    ok, why = variant_available(variant)
    if not ok:
        if variant.startswith(OPTIONAL_VARIANT_PREFIXES):
            pytest.skip(why)
        pytest.fail(f"{why} (the LLVM and scalar variants are required; see scripts/setup.sh)")
    return variant


@pytest.fixture(params=JIT_VARIANTS)
def jit_variant(request):
    """Each JIT variant, active; CUDA is skipped (with the reason) on machines without a GPU."""
    return require_variant(request.param)


@pytest.fixture
def llvm():
    return require_variant("llvm_ad_rgb")


@pytest.fixture
def scalar():
    yield require_variant("scalar_rgb")
    mi_opacorr.set_variant("llvm_ad_rgb")  # leave the main variant active for later tests


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture
def write_grid(tmp_path):
    """Write a [z, y, x] array as a .vol file in tmp_path and return its path."""
    counter = [0]

    def write(data: np.ndarray):
        counter[0] += 1
        return write_vol(tmp_path / f"grid{counter[0]}.vol", np.asarray(data, np.float32))

    return write


@pytest.fixture(autouse=True, scope="session")
def plan_cache(tmp_path_factory):
    """The read planner's cache in a folder of the test run, never the user's ~/.cache."""
    import os

    folder = tmp_path_factory.mktemp("plan-cache")
    before = os.environ.get("MI_OPACORR_CACHE_DIR")
    os.environ["MI_OPACORR_CACHE_DIR"] = str(folder)
    yield folder
    if before is None:
        os.environ.pop("MI_OPACORR_CACHE_DIR", None)
    else:
        os.environ["MI_OPACORR_CACHE_DIR"] = before
