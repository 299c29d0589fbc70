"""Numerical stability: every correction, N in {1, ..., 64}, degenerate and stiff voxels,
float32 (Dr.Jit) and float64 (numpy twin) paths, single voxels and whole renders."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import lanes, render, scene_dict, volume_dict
from hypothesis import given, settings
from hypothesis import strategies as st

from mi_opacorr import corrections as C
from mi_opacorr import twin as R

OVERSAMPLINGS = [1, 2, 3, 5, 8, 16, 32, 64]
MODES = list(C.CORRECTIONS)

#: The exact mode reproduces the unit sample's transparency 1 - a_1 (the issue's bound; the
#: measured worst case is 8.8e-7 at N = 64 with opaque later samples, from rounding a' = p a).
EXACT_TRANSPARENCY_ATOL = 1e-6
#: |p - p*| of the exact mode in float32 (the issue's bound; measured worst 3.4e-7).
EXACT_ROOT_ATOL = 1e-6
#: lacroute and exact on homogeneous voxels: both give 1 - (1 - a)^(1/N) (float32 rounding).
HOMOGENEOUS_ATOL = 2e-6
GEOMETRIC_HOMOGENEOUS_ATOL = 1e-5

SPECIAL = {
    "tiny": 1e-8,
    "denormal": 1e-40,          # below float32's normal range
    "almost_one": 1.0 - 1e-7,
    "one": 1.0,
}


def special_voxels(n: int, rng) -> dict[str, np.ndarray]:
    """Named stacks of voxels (axis 0: the N samples), as float32-representable float64."""
    voxels = {name: np.full((n, 4), value) for name, value in SPECIAL.items()}
    voxels["zero"] = np.zeros((n, 4))
    unit_zero = rng.random((n, 4)) * 0.5 + 0.5
    unit_zero[0] = 0.0
    voxels["unit_zero_large_later"] = unit_zero
    alternating = np.zeros((n, 4))
    alternating[1::2] = 1.0
    voxels["alternating_0_1"] = alternating
    voxels["alternating_1_0"] = 1.0 - alternating
    voxels["ramp_up"] = np.tile(np.linspace(0.0, 1.0, n)[:, None], (1, 4))
    voxels["ramp_down"] = voxels["ramp_up"][::-1].copy()
    voxels["random"] = rng.random((n, 64))
    voxels["random_near_one"] = 1.0 - rng.random((n, 64)) ** 4 * 1e-3
    voxels["random_tiny"] = rng.random((n, 64)) * 1e-6
    return {k: v.astype(np.float32).astype(np.float64) for k, v in voxels.items()}


def drjit_correct(mode: str, stack: np.ndarray) -> np.ndarray:
    if mode == "exact":
        return drjit_exact(stack)[1]
    out = C.CORRECTION_FUNCTIONS[mode](lanes(stack))
    dr.eval(out)  # one kernel for all N outputs (converting one by one recomputes p N times)
    return np.stack([np.asarray(v, np.float64) for v in out])


def drjit_exact(stack: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exact``'s root p and corrected opacities, evaluated together: one kernel per N for
    every test that asks (its 9 unrolled Newton steps over N = 64 samples take seconds to
    compile on an empty kernel cache; Dr.Jit's value numbering traces exact_scale's chain
    once for both outputs; :func:`helpers.lanes` lets later calls reuse it)."""
    samples = lanes(stack)
    p = C.exact_scale(samples)
    out = C.CORRECTION_FUNCTIONS["exact"](samples)
    dr.eval(p, out)
    return np.asarray(p, np.float64), np.stack([np.asarray(v, np.float64) for v in out])


def check_voxel_properties(stack, corrected, label):
    assert np.all(np.isfinite(corrected)), f"{label}: non-finite corrected opacity"
    assert np.all((corrected >= 0.0) & (corrected <= 1.0)), f"{label}: a' outside [0, 1]"
    intensity, opacity = R.composite(stack, corrected)
    assert np.all(np.isfinite(intensity)) and np.all((opacity >= 0) & (opacity <= 1)), label
    # accumulated opacity along the samples never decreases
    T = np.cumprod(1.0 - corrected, axis=0)
    assert np.all(np.diff(1.0 - T, axis=0) >= -1e-12), label


@pytest.mark.slow
@pytest.mark.parametrize("n", OVERSAMPLINGS)
@pytest.mark.parametrize("mode", MODES)
def test_special_voxels_float32(llvm, rng, mode, n):
    for name, stack in special_voxels(n, rng).items():
        check_voxel_properties(stack, drjit_correct(mode, stack), f"{mode} N={n} {name}")


@pytest.mark.parametrize("n", OVERSAMPLINGS)
@pytest.mark.parametrize("mode", MODES)
def test_special_voxels_float64(rng, mode, n):
    for name, stack in special_voxels(n, rng).items():
        # the twin may not rely on inf/NaN silently either (underflow to 0 is harmless)
        with np.errstate(all="raise", under="ignore"):
            corrected = R.correct(mode, stack)
        check_voxel_properties(stack, corrected, f"{mode} N={n} {name}")


@pytest.mark.slow
@pytest.mark.parametrize("n", OVERSAMPLINGS[1:])
def test_exact_root_and_transparency(llvm, rng, n):
    for name, stack in special_voxels(n, rng).items():
        p, corrected = drjit_exact(stack)
        want = R.newman_scale_exact(stack)
        # Denormal opacities are flushed to zero by the JIT (FTZ): F vanishes to working
        # precision and p is undetermined (every p gives the same empty voxel), so only the
        # transparency below is checked for them.
        if name != "denormal":
            assert np.abs(p - want).max() <= EXACT_ROOT_ATOL, name
        transparency = np.prod(1.0 - corrected, axis=0)
        err = np.abs(transparency - (1.0 - stack[0]))
        assert err.max() <= EXACT_TRANSPARENCY_ATOL, f"{name}: {err.max():.3g}"


def adversarial_voxels(rng, n: int, count: int = 40000) -> np.ndarray:
    """Random voxels mixed with special values (per voxel a random share of the samples is
    0, 1, 1e-8, 1 - 1e-7, 0.5 or 0.999), plus near-1 voxels and descending ramps."""
    special = np.array([0.0, 1.0, 1e-8, 1.0 - 1e-7, 0.5, 0.999])
    stack = rng.random((n, count))
    mask = rng.random((n, count)) < rng.random(count)[None]
    stack[mask] = rng.choice(special, mask.sum())
    stack[:, :5000] = 1.0 - rng.random((n, 5000)) ** 4 * 1e-3
    stack[:, 5000:10000] = np.sort(stack[:, 5000:10000], axis=0)[::-1]
    return stack.astype(np.float32).astype(np.float64)


#: Worst |p - p*| accepted for the fixed iteration count on the adversarial batch: half the
#: issue's bound, so the count is not tuned to the edge of this particular batch.
EXACT_COUNT_MARGIN_ATOL = 0.5 * EXACT_ROOT_ATOL


@pytest.mark.slow
def test_exact_iteration_count_is_sufficient_and_needed(llvm):
    """The fixed iteration count, justified on a large randomized and adversarial batch:
    EXACT_ITERATIONS meet half the bound for every N <= 64, two fewer miss it."""
    rng = np.random.default_rng(3)
    short = {}
    for n in (2, 3, 5, 8, 16, 32, 64):
        stack = adversarial_voxels(rng, n)
        want = R.newman_scale_exact(stack)
        errors = {}
        for k in (C.EXACT_ITERATIONS - 2, C.EXACT_ITERATIONS):
            p = C.exact_scale(lanes(stack), k)
            errors[k] = np.abs(np.asarray(p, np.float64) - want).max()
        assert errors[C.EXACT_ITERATIONS] <= EXACT_COUNT_MARGIN_ATOL, (n, errors)
        short[n] = errors[C.EXACT_ITERATIONS - 2]
    assert max(short.values()) > EXACT_ROOT_ATOL, short


#: The geometric mode's voxel transparency equals its target (issue 8's bound; measured worst
#: 3.2e-7 at N = 32, 64 on the adversarial batch).
GEOMETRIC_TRANSPARENCY_ATOL = 1e-6


@pytest.mark.parametrize("n", OVERSAMPLINGS[1:])
def test_geometric_transparency_is_its_target(llvm, n):
    stack = adversarial_voxels(np.random.default_rng(5), n, count=20000)
    corrected = drjit_correct("geometric", stack)
    with np.errstate(divide="ignore"):  # log1p(-1) = -inf: an opaque sample, target 0
        target = np.exp(np.sum(np.log1p(-np.minimum(stack, 1.0)), axis=0) / n)
    err = np.abs(np.prod(1.0 - corrected, axis=0) - target)
    assert err.max() <= GEOMETRIC_TRANSPARENCY_ATOL, err.max()
    # The same voxel transparency as Lacroute's per-sample correction.
    lacroute = np.prod(1.0 - drjit_correct("lacroute", stack), axis=0)
    assert np.abs(np.prod(1.0 - corrected, axis=0) - lacroute).max() <= 2e-6


@pytest.mark.parametrize("n", OVERSAMPLINGS)
def test_lacroute_and_exact_agree_on_homogeneous_voxels(llvm, n):
    a = np.linspace(0.0, 1.0, 201)
    stack = np.tile(a, (n, 1)).astype(np.float32).astype(np.float64)
    lacroute = drjit_correct("lacroute", stack)
    exact = drjit_correct("exact", stack)
    np.testing.assert_allclose(exact, lacroute, atol=HOMOGENEOUS_ATOL)
    if n > 1:  # geometric: the closed form of the homogeneous voxel is Lacroute's as well
        # (its last sample absorbs the float32 rounding of the other N - 1 factors: 4e-6 at
        # N = 64, measured)
        np.testing.assert_allclose(drjit_correct("geometric", stack), lacroute,
                                   atol=GEOMETRIC_HOMOGENEOUS_ATOL)
    np.testing.assert_allclose(lacroute, R.correct_lacroute(stack), atol=HOMOGENEOUS_ATOL)


# N from the tested set, so the JIT reuses one kernel per (mode, N) across examples.
voxel = st.sampled_from(OVERSAMPLINGS).flatmap(
    lambda n: st.lists(
        st.one_of(st.floats(0.0, 1.0, width=32), st.sampled_from([0.0, 1.0, 1e-8, 1e-40,
                                                                    1.0 - 1e-7])),
        min_size=n, max_size=n))


@pytest.mark.parametrize("n", [2, 3, 5])
@pytest.mark.parametrize("mode", MODES)
def test_smallest_denormal_voxels(llvm, mode, n):
    """a = 2^-149 (and mixed with normal values): exact's bracket once overflowed to NaN."""
    tiny = float(np.float32(2.0**-149))
    stack = np.array([[tiny, tiny, 0.5, tiny], [tiny, 0.5, tiny, 1.0]] + [[tiny] * 4] * (n - 2))
    corrected = drjit_correct(mode, stack)
    check_voxel_properties(stack, corrected, f"{mode}, N = {n}")


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(voxel)
def test_random_voxels_property(voxel_values):
    mi_variant_check()
    # Two identical lanes: width-1 arrays from the host may become kernel literals (one
    # compile per example).
    stack = np.repeat(np.asarray(voxel_values, np.float64)[:, None], 2, axis=1)
    corrected = {}
    for mode in MODES:
        corrected[mode] = drjit_correct(mode, stack) if len(stack) > 1 else stack
        check_voxel_properties(stack, corrected[mode], f"{mode}: {voxel_values}")
    if len(stack) > 1:
        transparency = np.prod(1.0 - corrected["exact"], axis=0)
        assert abs(transparency[0] - (1.0 - stack[0, 0])) <= EXACT_TRANSPARENCY_ATOL


def mi_variant_check():
    if not str(mi.variant()).startswith("llvm"):
        import mi_opacorr

        mi_opacorr.set_variant("llvm_ad_rgb")


# ------------------------------------------------------------------------- whole renders

#: Grid of every stability render: 4 x 4 x 8, so all volumes share one kernel per (mode, N).
GRID_SHAPE = (8, 4, 4)


def stability_volumes(rng) -> dict[str, tuple[np.ndarray, float]]:
    """(data, max_value) per case; max_value below the data gives opacities above 1."""
    z = np.arange(GRID_SHAPE[0])[:, None, None] * np.ones(GRID_SHAPE)
    return {
        "zero": (np.zeros(GRID_SHAPE), 255.0),
        "opaque": (np.full(GRID_SHAPE, 255.0), 255.0),
        "above_one": (np.full(GRID_SHAPE, 200.0), 20.0),
        "tiny": (np.full(GRID_SHAPE, 255e-8), 255.0),
        "alternating": (np.where(z % 2 == 0, 0.0, 255.0), 255.0),
        "ramp": (z * 255.0 / (GRID_SHAPE[0] - 1), 255.0),
        "random": (rng.random(GRID_SHAPE) * 255.0, 255.0),
    }


#: (mode, N) of the whole renders. The kernel unrolls N (its compile time grows with it: about
#: 20 s a kernel at N = 64 on an empty cache), and past the voxel the composite does not depend
#: on the mode, so every mode renders up to N = 16 and N = 32 once, with the default and the
#: paper's mode (every mode meets N = 64's voxels in the voxel-level tests above).
WHOLE_RENDER_CASES = [(mode, n) for mode in MODES for n in OVERSAMPLINGS if n <= 16] + [
    ("lacroute", 32), ("newman", 32)]


@pytest.mark.parametrize(("mode", "n"), WHOLE_RENDER_CASES)
def test_whole_renders_are_finite_and_bounded(llvm, write_grid, rng, mode, n):
    for name, (data, max_value) in stability_volumes(rng).items():
        scene = mi.load_dict(scene_dict(volume_dict(write_grid(data)), width=6, height=6,
                                        correction=mode, oversampling=n, max_value=max_value,
                                        termination_threshold=1.0))
        img = render(scene)
        label = f"{mode} N={n} {name}"
        assert np.all(np.isfinite(img)), label
        assert np.all((img[..., 3] >= 0.0) & (img[..., 3] <= 1.0 + 1e-6)), label
        assert np.all((img[..., 0] >= 0.0) & (img[..., 0] <= 1.0 + 1e-6)), label


@pytest.mark.parametrize("mode", MODES)
def test_opacity_non_decreasing_along_the_ray(llvm, write_grid, rng, mode):
    """Renders cut off by the camera's far clip plane after 1, 2, ... of the 8 unit steps
    (the integrator clips rays at ray.maxt): the accumulated opacity never decreases."""
    data = rng.random(GRID_SHAPE) * 255.0
    data[5] = 0.0  # a zero slice: newman's a_1 = 0 case along the way
    volume = volume_dict(write_grid(data), mi.ScalarTransform4f().translate(
        [-1.0, -1.0, -1.0]).scale([2.0, 2.0, 2.0]))  # 8 unit steps of 0.25 along z
    opacity = []
    for steps in range(1, GRID_SHAPE[0] + 1):
        scene = scene_dict(volume, width=6, height=6, correction=mode, oversampling=5,
                           max_value=255.0, termination_threshold=1.0)
        # camera at z = 3, volume front face at z = 1: clip `steps` unit steps behind it
        scene["sensor"]["far_clip"] = 2.0 + steps * 0.25
        opacity.append(render(mi.load_dict(scene))[..., 3])
    opacity = np.stack(opacity)
    assert np.all(np.diff(opacity, axis=0) >= -1e-6)
    assert np.all(opacity[0] < opacity[-1])  # the clip really shortened the rays
