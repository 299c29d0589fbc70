"""Piecewise-linear transfer functions: evaluation against the float64 twin, the unchanged
default, closed forms, convergence to the gold standard through the TF, presets, ParaView
files, gradients of the control values and every bad TF as one clear line."""

from __future__ import annotations

import json

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import camera_rays, render, scene_dict, volume_dict

from mi_opacorr import transfer
from mi_opacorr import twin as R
from mi_opacorr.classification import piecewise_linear
from mi_opacorr.gold import gold_intensity, point_sampled
from mi_opacorr.grid import volume_to_local
from mi_opacorr.scenes import default_scene
from mi_opacorr.volumes import EIGHT_BIT_MAX, marschner_lobb

OPACITY = "20 0 100 0.8 140 0.1 255 0.5"
COLOR = "0 0.8 0.1 0.2 128 0.2 0.7 0.3 255 0.1 0.3 0.9"
LIGHT = [0.3, -0.5, -1.0]

#: Renders against the twin (float32 march, same rays), as in tests/test_render.py.
TWIN_ATOL = 1e-5

#: Central finite differences of the summed image (step FD_STEP): relative agreement.
FD_STEP = 1e-3
FD_RTOL = 5e-3


def rows(text: str, stride: int) -> np.ndarray:
    return np.array(text.split(), float).reshape(-1, stride)


@pytest.fixture
def grid_file(write_grid, rng):
    data = (rng.random((5, 6, 7)) * 255.0).astype(np.float32)
    return data, write_grid(data)


def test_piecewise_linear_matches_numpy(llvm, rng):
    xs = np.sort(rng.random(6)) * 200.0
    ys = rng.random(6)
    s = np.concatenate([rng.random(500) * 300.0 - 50.0, xs])  # beyond both ends, on nodes
    got = np.asarray(piecewise_linear(tuple(xs), list(ys), mi.Float(s)))
    np.testing.assert_allclose(got, np.interp(s, xs, ys), atol=2e-6)
    one = np.asarray(piecewise_linear((3.0,), [0.25], mi.Float(s)))
    np.testing.assert_array_equal(one, 0.25)


def test_no_transfer_function_is_todays_kernel_bit_for_bit(llvm):
    """Without points, ``transfer_function = ramp`` (Eq 7) is the default: the same image,
    bit for bit, and the same kernel."""
    plain = mi.load_dict(default_scene(resolution=16, correction="lacroute", oversampling=3))
    ramp = mi.load_dict(default_scene(resolution=16, correction="lacroute", oversampling=3,
                                      transfer_function="ramp"))
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        hashes = []
        for scene in (plain, ramp):
            dr.kernel_history()
            image = np.asarray(mi.render(scene))
            hashes.append({k["hash"] for k in dr.kernel_history()
                           if k["type"] == dr.KernelType.JIT})
            if scene is plain:
                first = image
    np.testing.assert_array_equal(image, first)
    assert hashes[0] == hashes[1]


@pytest.mark.parametrize("transfer_kind", ["gray", "shaded"])
@pytest.mark.parametrize("points", [{"opacity_points": OPACITY}, {"color_points": COLOR},
                                    {"opacity_points": OPACITY, "color_points": COLOR}])
@pytest.mark.parametrize("mode", ["lacroute", "newman", "geometric"])
def test_transfer_function_renders_match_the_twin(llvm, grid_file, transfer_kind, points, mode):
    data, path = grid_file
    spec = scene_dict(volume_dict(path), correction=mode, oversampling=3,
                      transfer=transfer_kind, max_value=255.0, **points)
    shading = None
    if transfer_kind == "shaded":
        spec["light"] = {"type": "directional", "direction": LIGHT}
        shading = R.Shading(lights=[(LIGHT, [1.0, 1.0, 1.0])])
    scene = mi.load_dict(spec)
    img = render(scene)
    origins, directions, _ = camera_rays(scene)
    it = scene.integrator()
    grid = R.Grid(data.astype(np.float64), volume_to_local(it.volume))
    want, _ = R.render_rays(
        grid, origins, directions, max_value=255.0, unit_step=it.unit_step, correction=mode,
        oversampling=3, termination_threshold=it.termination_threshold, shading=shading,
        opacity_points=rows(points["opacity_points"], 2) if "opacity_points" in points else None,
        color_points=rows(points["color_points"], 4) if "color_points" in points else None)
    got = img[..., :3].reshape(-1, 3) if want.ndim == 2 else img[..., 0].ravel()
    assert got.max() > 0.1
    np.testing.assert_allclose(got, want, atol=TWIN_ATOL)


def test_constant_transfer_function_is_the_homogeneous_closed_form(llvm, write_grid, rng):
    """One opacity point a and one colour point c: every sample has (a, c), so an axis ray
    through L voxels composites to c (1 - (1 - a)^L) for the unit render and lacroute."""
    a, c = 0.3, (0.2, 0.5, 0.9)
    data = (rng.random((5, 4, 4)) * 255.0).astype(np.float32)  # values do not matter
    cube = mi.ScalarTransform4f().translate([-1.0, -1.0, -1.0]).scale(2.0)  # unit step: z's
    path = write_grid(data)
    for mode, n in (("none", 1), ("lacroute", 4)):
        scene = mi.load_dict(scene_dict(volume_dict(path, cube), width=4, height=4,
                                        correction=mode, oversampling=n,
                                        termination_threshold=1.0, opacity_points=f"7 {a}",
                                        color_points="7 " + " ".join(map(str, c))))
        img = render(scene)
        want = np.array(c) * (1.0 - (1.0 - a) ** data.shape[0])
        np.testing.assert_allclose(img[..., :3], np.broadcast_to(want, img[..., :3].shape),
                                   rtol=2e-6)


def test_lacroute_through_a_tf_converges_to_the_tf_gold(rng):
    """The sampling scheme with Lacroute's correction on the analytic Marschner–Lobb density
    through a sharp TF (a narrow opacity peak) tends to the gold standard integrated through
    the same TF, at a measured order of at least 0.8 in N."""
    peak = ((0.0, 0.0), (0.45, 0.0), (0.5, 0.9), (0.55, 0.0), (1.0, 0.0))
    xs, ys = np.array(peak).T

    def classify(rho):
        return np.interp(rho, xs, ys), rho

    origins = np.stack([rng.uniform(-0.8, 0.8, 200), rng.uniform(-0.8, 0.8, 200),
                        np.full(200, 3.0)], axis=-1)
    directions = np.tile([0.0, 0.0, -1.0], (200, 1))
    unit = 2.0 / 64
    gold, _ = gold_intensity(origins, directions, unit_step=unit, substeps=64,
                             classify=classify)
    errors = []
    for n in (2, 4, 8, 16):
        got = point_sampled(marschner_lobb, origins, directions, classify=classify,
                            unit_step=unit, correction="lacroute", oversampling=n,
                            sample_offset=0.0)
        errors.append(np.abs(got - gold).mean())
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < errors[0] / 4 and orders.mean() >= 0.8, (errors, orders)


def test_presets_on_a_known_histogram():
    rng = np.random.default_rng(5)
    air = rng.normal(10.0, 2.0, 60000)
    tissue = rng.normal(120.0, 5.0, 30000)
    dense = rng.normal(220.0, 3.0, 10000)
    data = np.concatenate([air, tissue, dense])
    low, high = transfer.window_defaults(data)
    assert 20.0 < low < 100.0, low  # between air and the object: air is transparent
    assert high == pytest.approx(np.percentile(data, transfer.WINDOW_HIGH_PERCENTILE))
    window = transfer.resolve_preset("window", data)
    assert window.opacity == ((low, 0.0), (high, 1.0))
    bone = transfer.resolve_preset("bone", data, 50.0, 250.0)
    assert bone.opacity == ((150.0, 0.0), (250.0, 1.0)) and bone.color[0][1:] == \
        transfer.BONE_COLOR
    assert transfer.resolve_preset("ramp", data).empty
    tissue_tf = transfer.resolve_preset("soft_tissue", data, 50.0, 250.0)
    assert max(a for _, a in tissue_tf.opacity[:3]) == transfer.TISSUE_OPACITY


def test_paraview_json(tmp_path, llvm, grid_file):
    path = tmp_path / "tf.json"
    path.write_text(json.dumps([{"Name": "mine", "RGBPoints": [0, 1, 0, 0, 255, 0, 0, 1],
                                 "Points": [0, 0, 0.5, 0, 128, 0.6, 0.5, 0, 255, 0.2, 0.5, 0]}]))
    tf = transfer.load_paraview(path)
    assert tf.opacity == ((0.0, 0.0), (128.0, 0.6), (255.0, 0.2))
    assert tf.color == ((0.0, 1.0, 0.0, 0.0), (255.0, 0.0, 0.0, 1.0))
    _, grid = grid_file
    from_file = render(mi.load_dict(scene_dict(volume_dict(grid), transfer_function=str(path))))
    from_points = render(mi.load_dict(scene_dict(
        volume_dict(grid), opacity_points="0 0 128 0.6 255 0.2",
        color_points="0 1 0 0 255 0 0 1")))
    np.testing.assert_array_equal(from_file, from_points)


@pytest.mark.parametrize("key", ["opacity_values", "color_values"])
@pytest.mark.parametrize("transfer_kind", ["gray", "shaded"])
def test_control_values_gradients_match_finite_differences(llvm, grid_file, key,
                                                           transfer_kind):
    _, path = grid_file
    spec = scene_dict(volume_dict(path), width=8, height=8, correction="newman",
                      oversampling=3, transfer=transfer_kind,
                      opacity_points="20 0.05 100 0.8 140 0.1 255 0.5", color_points=COLOR)
    if transfer_kind == "shaded":
        spec["light"] = {"type": "directional", "direction": LIGHT}
    scene = mi.load_dict(spec)
    reverse, central = reverse_and_central(scene, f"integrator.{key}", None)
    for i, (got, want) in enumerate(zip(reverse, central, strict=True)):
        assert got == pytest.approx(want, rel=FD_RTOL, abs=1e-3), (i, reverse, central)


def reverse_and_central(scene, name: str, indices) -> tuple[np.ndarray, list[float]]:
    """The reverse-mode gradient of the summed image w.r.t. the traversed ``name``, and its
    central finite differences at ``indices`` (None: all)."""
    params = mi.traverse(scene)
    base = np.array(params[name])
    dr.enable_grad(params[name])
    params.update()
    dr.backward(dr.sum(mi.render(scene, params), axis=None))
    reverse = np.array(dr.grad(params[name]))
    dr.disable_grad(params[name])
    indices = range(len(base)) if indices is None else indices

    def total(values):
        params[name] = mi.Float(values)
        params.update()
        return float(np.sum(render(scene)))

    central = []
    for i in indices:
        step = np.zeros_like(base)
        step[i] = FD_STEP
        central.append((total(base + step) - total(base - step)) / (2 * FD_STEP))
    params[name] = mi.Float(base)
    params.update()
    return reverse[list(indices)], central


@pytest.mark.parametrize(("params", "message"), [
    ({"opacity_points": "100 0 50 1"}, r"data values must be ascending, got \[100.0, 50.0\]"),
    ({"opacity_points": "0 0 50 1.5"}, r"opacities must lie in \[0, 1\]"),
    ({"color_points": "0 0 0 0 9 2 0 0"}, r"colours must lie in \[0, 1\]"),
    ({"opacity_points": "0 0 50"}, r"has 3 numbers, not a multiple of 2"),
    ({"color_points": "0 1 1 1 9 1"}, r"has 6 numbers, not a multiple of 4"),
    ({"opacity_points": " , "}, r"'opacity_points' is an empty list"),
    ({"opacity_points": "0 nan 9 1"}, r"holds NaN or Inf"),
    ({"opacity_points": "zero 1"}, r"must be numbers"),
    ({"transfer_function": "rainbow"}, r"unknown transfer function preset 'rainbow'; presets: "
                                       r"ramp, window, bone, soft_tissue"),
    ({"transfer_function": "missing.json"}, r"transfer function file missing.json does not "
                                            r"exist"),
    ({"transfer_function": "window", "window_low": 9.0, "window_high": 2.0},
     r"window_low 9.0 must be below window_high 2.0"),
])
def test_bad_transfer_functions(llvm, write_grid, params, message):
    path = write_grid(np.ones((3, 3, 3)))
    with pytest.raises(Exception, match=message):
        mi.load_dict(scene_dict(volume_dict(path), **params))


def test_malformed_paraview_json(llvm, write_grid, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(Exception, match=r"bad.json is not valid JSON"):
        mi.load_dict(scene_dict(volume_dict(write_grid(np.ones((3, 3, 3)))),
                                transfer_function=str(bad)))


def test_eight_bit_ramp_points_equal_eq7(llvm, grid_file):
    """Points 0 -> 0, 255 -> 1 for opacity and gray colour are Eq 7 with M = 255 (to float32
    rounding: the kernel differs, the function does not)."""
    _, path = grid_file
    eq7 = render(mi.load_dict(scene_dict(volume_dict(path), max_value=EIGHT_BIT_MAX,
                                         correction="lacroute", oversampling=2)))
    points = render(mi.load_dict(scene_dict(volume_dict(path), max_value=EIGHT_BIT_MAX,
                                            correction="lacroute", oversampling=2,
                                            opacity_points="0 0 255 1")))
    np.testing.assert_allclose(points, eq7, atol=1e-6)


# --------------------------------------------------------------------------- pre-integration

#: The TF table against Eq 7's analytic one, away from full opacity: its quadrature and
#: bilinear errors (preintegration.TABLE_ERROR and the 8192-point cumulative extinction).
TF_TABLE_ATOL = 2e-5


def cube_volume(path):
    return volume_dict(path, mi.ScalarTransform4f().translate([-1.0, -1.0, -1.0]).scale(2.0))


@pytest.mark.parametrize("transfer_kind", ["gray", "shaded"])
@pytest.mark.parametrize("n", [1, 3])
def test_preintegrated_table_through_an_eq7_tf_is_the_analytic_table(llvm, write_grid, rng,
                                                                      transfer_kind, n):
    """Points reproducing Eq 7 (opacity 0 -> 1 over [0, M], gray colour alike) through the
    TF table render as Eq 7's analytic table does."""
    path = write_grid((rng.random((8, 6, 6)) * 200.0).astype(np.float32))  # a < 0.8
    points = {"opacity_points": "0 0 255 1"}
    if transfer_kind == "gray":
        points["color_points"] = "0 0 0 0 255 1 1 1"
    images = []
    for extra in ({}, points):
        spec = scene_dict(cube_volume(path), width=8, height=8, correction="preintegrated",
                          oversampling=n, max_value=255.0, transfer=transfer_kind, **extra)
        spec["light"] = {"type": "directional", "direction": LIGHT}
        images.append(render(mi.load_dict(spec)))
    assert images[0].max() > 0.3
    np.testing.assert_allclose(images[1], images[0], atol=TF_TABLE_ATOL)


def test_transfer_table_entries_against_brute_force():
    """A narrow opacity peak: table entries against a 200000-step march of the segment."""
    from mi_opacorr import preintegration as P

    xs, ys = [0.0, 0.45, 0.5, 0.55, 1.0], [0.0, 0.0, 0.9, 0.0, 0.0]

    def classify(s):
        s = np.asarray(s)
        return np.interp(s, xs, ys), np.stack([s, 1.0 - s, 0.5 + 0 * s], axis=-1)

    table = P.transfer_table(classify, 0.5, 64)
    s = np.linspace(0.0, 1.0, 64)
    for i, j in ((19, 44), (44, 19), (30, 31), (0, 63), (32, 32)):
        u = (np.arange(200000) + 0.5) / 200000
        a, c = classify(s[i] + (s[j] - s[i]) * u)
        dtau = -np.log1p(-a) * 0.5 / u.size
        tau = np.cumsum(dtau)
        weight = np.exp(-(tau - dtau)) * -np.expm1(-dtau)  # this step's share of the light
        alpha = -np.expm1(-tau[-1])
        emission = (c * weight[:, None]).sum(0)
        assert table[i, j, 0] == pytest.approx(alpha, abs=1e-5), (i, j)  # 8192-point sigma
        np.testing.assert_allclose(table[i, j, 0] * table[i, j, 1:], emission, atol=2e-5)


#: Lacroute's samples of the fine reference (float64 twin): a left Riemann sum of the optical
#: depth, error O(1/N): ~4e-5 on these rays at 4096, below the table's error.
FINE_LACROUTE_N = 4096
#: preintegrated through the TF table against the fine reference on voxel-column rays: the
#: table's bilinear error over 8 segments plus the reference's own (measured 3.4e-5 to 4.0e-5
#: at N = 1..4).
ALIGNED_SEGMENTS_ATOL = 1e-4


def test_preintegrated_through_a_tf_is_exact_on_aligned_segments(llvm, write_grid, rng):
    """On axis rays through voxel centres the data are linear between centres, and the
    segments run from sample to sample on the grid of the other modes (offset 1/2: the unit
    samples on the centres), so at every N they are integrated exactly: the error is the
    table's and the fine reference's own. (Segments tiled from the box entry straddled the
    centres' kinks at odd N: error 0.086 at N = 1.)"""
    data = (rng.random((8, 6, 6)) * 255.0).astype(np.float32)
    path = write_grid(data)

    def scene(n):
        return mi.load_dict(scene_dict(
            cube_volume(path), width=6, height=6, correction="preintegrated", oversampling=n,
            termination_threshold=1.0, opacity_points=OPACITY, color_points=COLOR))

    reference = None
    for n in (1, 2, 3, 4):
        s = scene(n)
        if reference is None:
            origins, directions, _ = camera_rays(s)
            it = s.integrator()
            reference, _ = R.render_rays(
                R.Grid(data.astype(np.float64), volume_to_local(it.volume)), origins,
                directions, max_value=it.max_value, unit_step=it.unit_step,
                correction="lacroute", oversampling=FINE_LACROUTE_N, termination_threshold=1.0,
                opacity_points=rows(OPACITY, 2), color_points=rows(COLOR, 4))
            assert reference.max() > 0.1
        got = render(s)[..., :3].reshape(-1, 3)
        error = np.abs(got - reference).max()
        assert error < ALIGNED_SEGMENTS_ATOL, (n, error)


def test_preintegrated_table_follows_the_traversed_tf(llvm, write_grid, rng):
    path = write_grid((rng.random((5, 6, 7)) * 255.0).astype(np.float32))
    kw = dict(correction="preintegrated", oversampling=2, color_points=COLOR)
    scene = mi.load_dict(scene_dict(volume_dict(path), opacity_points=OPACITY, **kw))
    params = mi.traverse(scene)
    params["integrator.opacity_values"] = mi.Float([0.2, 0.4, 0.6, 0.1])
    params.update()
    fresh = mi.load_dict(scene_dict(volume_dict(path), opacity_points="20 0.2 100 0.4 140 0.6 "
                                    "255 0.1", **kw))
    np.testing.assert_allclose(render(scene), render(fresh), atol=1e-6)


def long_tf(k: int = 40) -> tuple[str, str]:
    """A smooth TF of k points (beyond TF_DIRECT_MAX_POINTS: evaluated from a table)."""
    xs = np.linspace(0.0, 255.0, k)
    opacity = 0.5 + 0.4 * np.sin(xs / 20.0)
    colour = np.stack([0.5 + 0.5 * np.sin(xs / 30.0 + c) for c in range(3)], axis=-1)
    return (" ".join(f"{x:.6g} {y:.6g}" for x, y in zip(xs, opacity, strict=True)),
            " ".join(f"{x:.6g} " + " ".join(f"{c:.6g}" for c in row)
                     for x, row in zip(xs, colour, strict=True)))


def test_long_transfer_function_from_its_table_matches_the_twin(llvm, grid_file):
    from mi_opacorr.classification import TF_DIRECT_MAX_POINTS

    opacity, colour = long_tf()
    assert len(opacity.split()) // 2 > TF_DIRECT_MAX_POINTS
    data, path = grid_file
    scene = mi.load_dict(scene_dict(volume_dict(path), correction="lacroute", oversampling=2,
                                    opacity_points=opacity, color_points=colour))
    img = render(scene)
    origins, directions, _ = camera_rays(scene)
    it = scene.integrator()
    want, _ = R.render_rays(R.Grid(data.astype(np.float64), volume_to_local(it.volume)),
                            origins, directions, max_value=it.max_value,
                            unit_step=it.unit_step, correction="lacroute", oversampling=2,
                            termination_threshold=it.termination_threshold,
                            opacity_points=rows(opacity, 2), color_points=rows(colour, 4))
    # a 4096-entry table of a smooth function: interpolation error ~(1/4096)^2 of its range
    np.testing.assert_allclose(img[..., :3].reshape(-1, 3), want, atol=5e-6)
    reverse, central = reverse_and_central(scene, "integrator.opacity_values", [20])
    assert reverse[0] == pytest.approx(central[0], rel=FD_RTOL)


#: The TF table (256^2, uniform, bilinear) against exact segments on a smooth TF.
TF_TABLE_RENDER_ATOL = 5e-5  # measured 8e-6


@pytest.mark.parametrize("transfer_kind", ["gray", "shaded"])
@pytest.mark.parametrize("n", [1, 2])
def test_preintegrated_through_a_tf_matches_the_twins_exact_segments(llvm, grid_file,
                                                                     transfer_kind, n):
    data, path = grid_file
    opacity, colour = "0 0.05 128 0.4 255 0.2", "0 0.9 0.2 0.1 255 0.1 0.4 0.9"
    spec = scene_dict(volume_dict(path), correction="preintegrated", oversampling=n,
                      transfer=transfer_kind, opacity_points=opacity, color_points=colour,
                      termination_threshold=1.0)
    shading = None
    if transfer_kind == "shaded":
        spec["light"] = {"type": "directional", "direction": LIGHT}
        shading = R.Shading(lights=[(LIGHT, [1.0, 1.0, 1.0])])
    scene = mi.load_dict(spec)
    img = render(scene)[..., :3].reshape(-1, 3)
    origins, directions, _ = camera_rays(scene)
    it = scene.integrator()
    want, _ = R.render_rays(R.Grid(data.astype(np.float64), volume_to_local(it.volume)),
                            origins, directions, max_value=it.max_value,
                            unit_step=it.unit_step, correction="preintegrated",
                            oversampling=n, shading=shading, opacity_points=rows(opacity, 2),
                            color_points=rows(colour, 4))
    assert img.max() > 0.1
    np.testing.assert_allclose(img, want, atol=TF_TABLE_RENDER_ATOL)


def test_registered_corrections_apply_through_the_tf(llvm, grid_file):
    """A registered twin of lacroute renders bit-identically to lacroute through a TF."""
    from mi_opacorr import corrections

    corrections.register_correction("lacroute_twin_tf", corrections.correct_lacroute)
    _, path = grid_file
    try:
        images = [render(mi.load_dict(scene_dict(volume_dict(path), correction=mode,
                                                 oversampling=3, opacity_points=OPACITY,
                                                 color_points=COLOR)))
                  for mode in ("lacroute", "lacroute_twin_tf")]
    finally:  # the registry is the process's: later tests list the built-in names only
        corrections.CORRECTION_FUNCTIONS.pop("lacroute_twin_tf")
    np.testing.assert_array_equal(images[0], images[1])
