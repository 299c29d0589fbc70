"""Pre-integrated segments (table builder and integrator) and jittered ray starts."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import camera_rays, render, scene_dict, volume_dict

from mi_opacorr import preintegration as P
from mi_opacorr import twin as R
from mi_opacorr.grid import volume_to_local

#: Float64 segment formula vs a brute-force midpoint march with BRUTE_STEPS steps (second
#: order: error ~ sigma'' / (24 n^2), ~4e-10 for values away from 1).
BRUTE_STEPS = 20000
SEGMENT_ATOL = 1e-8

#: The integrator (float32, bilinear table) vs the float64 caster with exact segments: the
#: table's error (preintegration.TABLE_ERROR per segment, measured 2e-6 on average) on a few
#: tens of segments plus float32 compositing (measured: 2.8e-5).
PREINTEGRATED_ATOL = 1e-4

#: The ramp test sums ~12 N table lookups whose errors share a sign along a ramp (up to 1e-5
#: each at R = 256); measured 4e-5.
RAMP_ATOL = 1e-4

LENGTHS = (1.0, 0.5, 0.2, 1.0 / 16)


def brute_segment(s_f: float, s_b: float, length: float) -> tuple[float, float]:
    """Midpoint march of the emission–absorption ODE over a linear segment (independent of
    the closed form)."""
    u = (np.arange(BRUTE_STEPS) + 0.5) / BRUTE_STEPS
    s = s_f + (s_b - s_f) * u
    seg_T = (1.0 - s) ** (length / BRUTE_STEPS)  # exact for constant s on each sub-step
    T_before = np.concatenate([[1.0], np.cumprod(seg_T)[:-1]])
    return 1.0 - np.prod(seg_T), float(np.sum(T_before * s * (1.0 - seg_T)))


# --------------------------------------------------------------------------- numerics


@pytest.mark.parametrize("length", LENGTHS)
def test_segment_matches_brute_force(rng, length):
    pairs = rng.uniform(0.0, 0.95, (40, 2))
    pairs[:5, 1] = pairs[:5, 0]  # homogeneous segments
    pairs[5:10, 1] = pairs[5:10, 0] + 1e-7  # the divided difference's cancellation range
    alpha, intensity = P.segment(pairs[:, 0], pairs[:, 1], length)
    for (s_f, s_b), a, i in zip(pairs, alpha, intensity, strict=True):
        want_a, want_i = brute_segment(s_f, s_b, length)
        assert abs(a - want_a) < SEGMENT_ATOL and abs(i - want_i) < SEGMENT_ATOL, (s_f, s_b)


def test_homogeneous_segment_is_lacroute(rng):
    s = rng.random(100)
    for length in LENGTHS:
        alpha, intensity = P.segment(s, s, length)
        np.testing.assert_allclose(alpha, 1.0 - (1.0 - s) ** length, rtol=1e-12)
        np.testing.assert_allclose(intensity, s * alpha, rtol=1e-12)


def test_segments_touching_full_opacity_are_finite():
    """Sigma is finite up to s = 1: a ramp to 1 has finite optical depth (the brute force
    converges to it slowly there, so it is checked with 100x the steps and a looser bound)."""
    s_f = np.array([0.0, 0.5, 0.999, 1.0, 1.0, 1.0])
    s_b = np.array([1.0, 1.0, 1.0, 0.3, 0.0, 1.0])
    alpha, intensity = P.segment(s_f, s_b, 1.0)
    assert np.all(np.isfinite(alpha)) and np.all(np.isfinite(intensity))
    assert alpha[-1] == 1.0 and intensity[-1] == 1.0  # both ends opaque
    assert np.all(intensity <= alpha) and np.all(alpha[:-1] < 1.0)
    # closed form of the ramp 0 -> 1: alpha = 1 - exp(-Sigma(1)) = 1 - 1/e
    assert abs(alpha[0] - (1.0 - np.exp(-1.0))) < 1e-15
    global BRUTE_STEPS
    saved, BRUTE_STEPS = BRUTE_STEPS, 400_000
    try:
        for k in range(5):
            want_a, want_i = brute_segment(s_f[k], s_b[k], 1.0)
            assert abs(alpha[k] - want_a) < 1e-5 and abs(intensity[k] - want_i) < 1e-5
    finally:
        BRUTE_STEPS = saved
    tab = P.table(1.0)
    assert np.all(np.isfinite(tab)) and tab[-1, -1, 0] == 1.0


@pytest.mark.parametrize("length", LENGTHS)
def test_table_error_is_bounded(rng, length):
    """The default table's bilinear error stays below TABLE_ERROR; the same resolution on a
    uniform grid (no warp towards s = 1) is far worse: the warp is what buys the accuracy."""
    s_f, s_b = rng.random(20000), rng.random(20000)
    s_b[:2000] = 1.0 - rng.random(2000) * 1e-3  # near full opacity
    want_a, want_i = P.segment(s_f, s_b, length)
    got_a, got_i = P.lookup(P.table(length), s_f, s_b)
    assert np.abs(got_a - want_a).max() < P.TABLE_ERROR
    assert np.abs(got_i - want_i).max() < P.TABLE_ERROR
    s = np.linspace(0.0, 1.0, P.DEFAULT_RESOLUTION)  # the same table without the warp
    a, _ = P.segment(s[:, None], s[None, :], length)
    uniform = a[..., None]
    x, y = s_f * (len(s) - 1), s_b * (len(s) - 1)
    i0, j0 = np.minimum(x.astype(int), len(s) - 2), np.minimum(y.astype(int), len(s) - 2)
    fx, fy = x - i0, y - j0
    lin = ((1 - fx) * (1 - fy) * uniform[i0, j0, 0] + fx * (1 - fy) * uniform[i0 + 1, j0, 0]
           + (1 - fx) * fy * uniform[i0, j0 + 1, 0] + fx * fy * uniform[i0 + 1, j0 + 1, 0])
    assert np.abs(lin - want_a).max() > 5 * P.TABLE_ERROR


# --------------------------------------------------------------------------- renders


def column_scene(write_grid, profile: np.ndarray, **kw):
    """4 x 4 x len(profile) grid, voxel spacing 0.5, data depending on z only; orthographic
    rays along -z through the whole column (every pixel sees the same profile)."""
    depth = len(profile)
    data = np.broadcast_to(np.asarray(profile, np.float32)[:, None, None], (depth, 4, 4))
    to_world = mi.ScalarTransform4f().translate([-1.0, -1.0, -depth * 0.25]).scale(
        [2.0, 2.0, depth * 0.5])
    kw.setdefault("termination_threshold", 1.0)
    kw.setdefault("max_value", 255.0)
    # the camera stays outside the box (the near clip would otherwise shift t_enter)
    return mi.load_dict(scene_dict(volume_dict(write_grid(np.ascontiguousarray(data)),
                                               to_world), width=4, height=4,
                                   origin=(0.0, 0.0, depth + 2.0), **kw))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_linear_ramp_matches_closed_form(llvm, write_grid, n):
    """Data linear along the ray between the outer voxel centres (constant beyond, where
    lookups clamp): the segments run between the samples of the other modes (offset 1/2:
    the unit samples on the voxel centres), from the first centre to one voxel past the
    last, so at every N their ends include the centres, every segment is exactly linear and
    the render is the exact integral over that interval. Its opacity has a closed form,
    1 - exp(-tau) with tau = (Sigma(s_a) - Sigma(s_b)) / slope per linear piece; its
    intensity is checked against a dense march."""
    depth = 12
    values = np.linspace(0.05, 0.9, depth)  # s at the voxel centres, front (top) first
    scene = column_scene(write_grid, (values * 255.0)[::-1], correction="preintegrated",
                         oversampling=n)
    img = render(scene)
    start, end = 0.5, depth + 0.5  # from the first sample to the next after the last voxel

    def s_at(x):  # x in voxels from the front face; clamped beyond the outer centres
        return np.interp(x, np.arange(depth) + 0.5, values)

    # closed-form optical depth of the piecewise-linear profile
    knots = np.unique(np.clip([start, 0.5, depth - 0.5, end], start, end))
    tau = 0.0
    for a, b in zip(knots[:-1], knots[1:], strict=True):
        tau += P.optical_depth(s_at(a), s_at(b), b - a)
    np.testing.assert_allclose(img[..., 3], 1.0 - np.exp(-tau), atol=RAMP_ATOL)
    # dense march for the intensity (independent of the segment formula)
    steps = 200_000
    x = start + (np.arange(steps) + 0.5) * (end - start) / steps
    s = s_at(x)
    seg_T = (1.0 - s) ** ((end - start) / steps)
    T_before = np.concatenate([[1.0], np.cumprod(seg_T)[:-1]])
    want = np.sum(T_before * s * (1.0 - seg_T))
    np.testing.assert_allclose(img[..., 0], want, atol=RAMP_ATOL)


@pytest.mark.parametrize("n", [1, 3])
def test_constant_data_is_homogeneous_closed_form(llvm, write_grid, n):
    a, depth = 0.3, 6
    img = render(column_scene(write_grid, np.full(depth, a * 255.0),
                              correction="preintegrated", oversampling=n))
    # the constant value falls between table entries: bilinear error on each of the N depth
    # segments (the ramp's bound)
    np.testing.assert_allclose(img[..., 0], a * (1.0 - (1.0 - a) ** depth), atol=RAMP_ATOL)
    np.testing.assert_allclose(img[..., 3], 1.0 - (1.0 - a) ** depth, atol=RAMP_ATOL)


def random_scene(write_grid, rng, sensor="perspective", **kw):
    data = rng.random((7, 6, 5)).astype(np.float32) * 200.0
    data[2:4, 2:4, :] = 0.0
    data[5, 1:3, 1:4] = 255.0  # full opacity
    to_world = mi.ScalarTransform4f().translate([-0.9, -0.8, -0.7]).scale([1.7, 1.5, 1.3])
    kw.setdefault("termination_threshold", 1.0)
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data), to_world), sensor=sensor,
                                    width=12, height=10, origin=(0.4, 0.3, 3.0),
                                    max_value=255.0, **kw))
    return scene, data


def reference(scene, data, **kw):
    integrator = scene.integrator()
    origins, directions, shape = camera_rays(scene)
    grid = R.Grid(data, volume_to_local(integrator.volume))
    intensity, opacity = R.render_rays(grid, origins, directions, max_value=255.0,
                                       unit_step=integrator.unit_step, **kw)
    return intensity.reshape(shape + intensity.shape[1:]), opacity.reshape(shape)


@pytest.mark.parametrize("sensor", ["orthographic", "perspective"])
@pytest.mark.parametrize("n", [1, 2, 5])
def test_matches_reference(jit_variant, write_grid, rng, sensor, n):
    scene, data = random_scene(write_grid, rng, sensor, correction="preintegrated",
                               oversampling=n)
    img = render(scene)
    want_i, want_a = reference(scene, data, correction="preintegrated", oversampling=n)
    assert np.all(np.isfinite(img)) and want_a.max() > 0.5
    np.testing.assert_allclose(img[..., 0], want_i, atol=PREINTEGRATED_ATOL)
    np.testing.assert_allclose(img[..., 3], want_a, atol=PREINTEGRATED_ATOL)


def test_shaded_matches_reference(llvm, write_grid, rng):
    travel = [0.3, -0.5, -1.0]
    scene, data = random_scene(write_grid, rng, correction="preintegrated", oversampling=2,
                               transfer="shaded")
    d = scene_dict(volume_dict(write_grid(data), mi.ScalarTransform4f().translate(
        [-0.9, -0.8, -0.7]).scale([1.7, 1.5, 1.3])), sensor="perspective", width=12, height=10,
        origin=(0.4, 0.3, 3.0), max_value=255.0, correction="preintegrated", oversampling=2,
        transfer="shaded", termination_threshold=1.0)
    d["light"] = {"type": "directional", "direction": travel}
    scene = mi.load_dict(d)
    want, _ = reference(scene, data, correction="preintegrated", oversampling=2,
                        shading=R.Shading(lights=[(travel, [1.0, 1.0, 1.0])]))
    np.testing.assert_allclose(render(scene)[..., :3], want, atol=PREINTEGRATED_ATOL)


def test_scalar_variant_matches_reference(scalar, write_grid, rng):
    scene, data = random_scene(write_grid, rng, "orthographic", correction="preintegrated",
                               oversampling=2)
    want_i, _ = reference(scene, data, correction="preintegrated", oversampling=2)
    np.testing.assert_allclose(render(scene)[..., 0], want_i, atol=PREINTEGRATED_ATOL)


# --------------------------------------------------------------------------- jitter

JITTER_SPP = 64


def test_jitter_on_homogeneous_column_is_exact(llvm, write_grid):
    """Constant data: where the samples sit does not matter, so every jittered sample gives
    the unit closed form."""
    a, depth = 0.4, 5
    img = np.array(mi.render(column_scene(write_grid, np.full(depth, a * 255.0), jitter=True,
                                          correction="lacroute", oversampling=3), spp=4))
    np.testing.assert_allclose(img[..., 0], a * (1.0 - (1.0 - a) ** depth), atol=2e-6)


@pytest.mark.parametrize("mode", ["lacroute", "preintegrated"])
def test_jitter_averages_over_sample_offsets(llvm, write_grid, rng, mode):
    """With a non-jittered stratified sampler, the jitter values of a pixel's 64 samples are
    the stratum midpoints (i + 1/2) / 64; on a column whose data depend on z only every
    sample's ray sees the same profile, so the pixel equals the reference caster averaged over
    those 64 sample offsets."""
    profile = rng.random(9) * 230.0
    scene = column_scene(write_grid, profile, jitter=True, correction=mode, oversampling=2)
    img = np.array(mi.render(scene, spp=JITTER_SPP), np.float64)
    origins, directions, _ = camera_rays(scene)
    integrator = scene.integrator()
    grid = R.Grid(np.broadcast_to(profile[:, None, None], (9, 4, 4)),
                  volume_to_local(integrator.volume))
    offsets = (np.arange(JITTER_SPP) + 0.5) / JITTER_SPP
    want = np.mean([R.render_rays(grid, origins[:1], directions[:1], max_value=255.0,
                                  unit_step=integrator.unit_step, correction=mode,
                                  oversampling=2, sample_offset=x)[0][0] for x in offsets])
    fixed = R.render_rays(grid, origins[:1], directions[:1], max_value=255.0,
                          unit_step=integrator.unit_step, correction=mode, oversampling=2)[0][0]
    np.testing.assert_allclose(img[..., 0], want, atol=2e-5)
    assert abs(fixed - want) > 1e-3  # the offset matters on this profile: not vacuous


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(("key", "value", "message"), [
    ("preintegration_resolution", 1, "'preintegration_resolution' must be an integer >= 2"),
    ("preintegration_resolution", 2.5, "'preintegration_resolution' must be an integer >= 2"),
    ("jitter", "yes", "'jitter' must be a boolean"),
    ("correction", "pre", "allowed values: none, lacroute, newman, exact, geometric, "
                          "preintegrated"),
])
def test_bad_parameters(llvm, write_grid, key, value, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict(scene_dict(volume_dict(write_grid(np.ones((3, 3, 3)))), **{key: value}))


@pytest.mark.parametrize("jitter", [False, True])
def test_rays_missing_the_box_read_no_memory_outside_it(llvm, write_grid, rng, capfd, jitter):
    """Axis-aligned rays beside the box have t_enter = inf, and o + inf * 0 is NaN: before the
    fix its gather index wrapped to 2^32 - 1 and read before the grid (a segfault on some
    shapes). Dr.Jit's debug mode bounds-checks every gather and reports it on stderr."""
    import drjit as dr

    data = (rng.random((5, 6, 7)) * 255.0).astype(np.float32)
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data)), width=8, height=8,
                                    correction="preintegrated", oversampling=2,
                                    max_value=255.0, jitter=jitter))
    capfd.readouterr()
    with dr.scoped_set_flag(dr.JitFlag.Debug, True):
        img = np.array(mi.render(scene, spp=1))
    assert "out-of-bounds" not in capfd.readouterr().err
    assert np.isfinite(img).all() and img[..., 3].max() > 0.0 and img[0, 0, 3] == 0.0


def test_eval_gradient_of_nan_points_is_nan(llvm, write_grid, capfd):
    import drjit as dr

    data = np.linspace(0.0, 255.0, 5 * 6 * 7, dtype=np.float32).reshape(5, 6, 7)
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(data)), transfer="shaded"))
    p = mi.Point3f([0.5, float("nan")], [0.5, 0.5], [0.5, 0.5])
    capfd.readouterr()
    with dr.scoped_set_flag(dr.JitFlag.Debug, True):
        value, gradient = scene.integrator().eval_gradient(p)
        value, gradient = np.array(value), np.array(gradient)
    assert "out-of-bounds" not in capfd.readouterr().err
    assert np.isfinite(value[0]) and np.isnan(value[1]) and np.isnan(gradient[:, 1]).all()
