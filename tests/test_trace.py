"""Trace-time specialization, checked on Dr.Jit's kernel history (no timing involved)."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import pytest
from helpers import march_kernels

from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.scenes import default_scene

RESOLUTION = 16


def render_kernels(**kw) -> list[dict]:
    """The JIT kernels one render launches to march the image's rays."""
    scene = mi.load_dict(default_scene(resolution=RESOLUTION, **kw))
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()  # clear
        dr.eval(mi.render(scene))
        history = dr.kernel_history()
    return march_kernels(history, RESOLUTION * RESOLUTION)


def test_one_kernel_per_render(llvm):
    kernels = render_kernels(correction="newman", oversampling=5)
    assert len(kernels) == 1


@pytest.mark.parametrize("mode", CORRECTIONS)
def test_unit_sampling_traces_no_correction(llvm, mode):
    """With N = 1 every mode traces the very same kernel (same hash): no correction code."""
    assert render_kernels(correction=mode, oversampling=1)[0]["hash"] == \
        render_kernels(correction="none", oversampling=1)[0]["hash"]


def test_correction_code_only_where_used(llvm):
    ops = {mode: render_kernels(correction=mode, oversampling=5)[0]["operation_count"]
           for mode in CORRECTIONS}
    assert ops["none"] < ops["newman"] < ops["lacroute"]  # N polynomial pows cost more than a fit
    assert ops["exact"] > ops["newman"]  # the Newton iterations on top of the fit's pieces
    # geometric's 3 library transcendentals, Newton step and last-sample fix-up per voxel
    # outweigh lacroute's 2N short polynomials (mi_opacorr.fastmath) at N = 5
    assert ops["lacroute"] < ops["geometric"] < ops["exact"]
    off = render_kernels(correction="none", oversampling=5, termination_threshold=1.0)[0]
    assert off["operation_count"] < ops["none"]  # no termination test when it is disabled
