"""The grid re-stored along the rays (:mod:`mi_opacorr.axis_views`): orthographic renders
along y or z march a twin whose x is the rays' axis. Its bricks hold the same voxels at the
same world points (against the float64 unbricked values), its renders equal the plain
render's to float rounding (the lerps in another axis order), it follows a new transfer
function, fits the lookup budget or is not made, and is taken only where it applies."""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest
from helpers import empty_cornered_raw

from mi_opacorr import axis_views, load_volume
from mi_opacorr.storage import unbrick
from mi_opacorr.volume_scenes import volume_scene

pytestmark = pytest.mark.usefixtures("llvm")  # the tiled render is the LLVM variants'

DIMS = (20, 13, 27)  # no side a multiple of a brick: padding on every axis
RESOLUTION = (24, 20)
#: The renders of a twin differ from the plain render's by float rounding (lerp order).
ROUNDING = 2e-6


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    path = empty_cornered_raw(tmp_path_factory.mktemp("twins"), DIMS, 29, (12, 8))
    return load_volume(path, dims=DIMS, dtype="uint8")


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    """Random voxels in an off-centre box, zeros around it: most macro cells empty."""
    data = np.zeros(DIMS[::-1], np.uint8)
    rng = np.random.default_rng(31)
    data[10:25, 5:12, 2:9] = rng.integers(40, 220, (15, 7, 7))
    path = tmp_path_factory.mktemp("sparse") / "sparse.raw"
    data.tofile(path)
    return load_volume(path, dims=DIMS, dtype="uint8")


def images(scene) -> tuple[np.ndarray, np.ndarray]:
    """The image with the twins where the render takes them, and without."""
    out = []
    for twins in (True, False):
        scene.integrator()._axis_twins = twins
        out.append(np.asarray(mi.render(scene)))
    return tuple(out)


def twin_axes(scene) -> list[int]:
    return [a for a, v in scene.integrator()._axis_views._views.items() if v is not None]


@pytest.mark.parametrize("axis", [1, 2])
def test_twin_bricks_hold_the_same_voxels_at_the_same_world_points(volume, axis):
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION))
    grid = scene.integrator().grid
    twin = axis_views.twin_grid(grid, axis)
    perm = axis_views.PERMUTATIONS[axis]
    words, turned = grid.data(), twin.data()
    values = unbrick(np.asarray(words.words).view(np.uint8), words.layout, grid.resolution)
    twin_values = unbrick(np.asarray(turned.words).view(np.uint8), turned.layout,
                          twin.resolution)
    assert twin.resolution == tuple(DIMS[a] for a in perm)
    # voxel (x, y, z) of the grid is voxel (c[perm[0]], c[perm[1]], c[perm[2]]) of the twin
    rng = np.random.default_rng(3)
    for c in rng.integers(0, DIMS, (50, 3)):
        t = [c[a] for a in perm]
        assert twin_values[t[2], t[1], t[0]] == values[c[2], c[1], c[0]]
        world = np.linalg.inv(grid.to_grid) @ np.array([*c, 1.0])
        assert np.allclose(twin.to_grid @ world, [*t, 1.0], atol=1e-9)
    lo, hi = words.ranges
    twin_lo, twin_hi = turned.ranges
    assert twin_lo.min() == lo.min() and twin_hi.max() == hi.max()
    assert np.array_equal(np.sort(twin_hi.ravel()), np.sort(hi.ravel()))


@pytest.mark.parametrize("view", ["-z", "+y"])  # both axes, both directions
@pytest.mark.parametrize("parameters", [
    {"oversampling": 1},
    {"oversampling": 2, "read_strategy": "words"},  # no tables
    {"oversampling": 3, "correction": "newman", "transfer_function": "window"},
    {"oversampling": 2, "transfer": "shaded"},
    {"oversampling": 2, "correction": "preintegrated", "jitter": True},
], ids=["N1", "words N2", "newman window", "shaded", "preintegrated jitter"])
def test_twin_renders_equal_the_plain_render(volume, view, parameters):
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, **parameters))
    twin, plain = images(scene)
    assert twin_axes(scene) == [1 if "y" in view else 2]
    assert plain.max() > 0.05  # the views see the volume
    assert np.abs(twin - plain).max() <= ROUNDING


@pytest.mark.parametrize("strategy, transfer, view", [
    ("float_table", "shaded", "-z"), ("face_words", "shaded", "-y"),
    ("gradient_words", "shaded", "+z"), ("words", "shaded", "-y"), ("face_words", "gray", "+z")])
def test_twin_of_every_read_strategy(volume, view, strategy, transfer):
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, oversampling=2,
                                      transfer=transfer, read_strategy=strategy))
    twin, plain = images(scene)
    view_of_twin = scene.integrator()._axis_views._views[1 if "y" in view else 2]
    assert view_of_twin.reads.strategy.name == strategy
    assert np.abs(twin - plain).max() <= ROUNDING


@pytest.mark.parametrize("view, oversampling", [("-z", 1), ("+y", 3)])
def test_twin_skips_the_same_empty_space(sparse, view, oversampling):
    scene = mi.load_dict(volume_scene(sparse, view, RESOLUTION, oversampling=oversampling))
    twin, plain = images(scene)
    view_of_twin = scene.integrator()._axis_views._views[1 if "y" in view else 2]
    assert view_of_twin.plan.skip is not None and view_of_twin.plan.visible is not None
    assert plain.max() > 0.05
    assert np.abs(twin - plain).max() <= ROUNDING


@pytest.mark.parametrize("view", ["+x", "-x", "30,20"])
def test_views_along_x_or_oblique_make_no_twin(volume, view):
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION))
    mi.render(scene)
    assert twin_axes(scene) == []


def test_perspective_views_make_no_twin(volume):
    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, fov=40.0))
    mi.render(scene)
    assert twin_axes(scene) == []


def test_twin_follows_a_new_transfer_function(volume):
    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, oversampling=2))
    mi.render(scene)
    assert twin_axes(scene) == [2]
    integrator = scene.integrator()
    # an opacity that is 0 below 150: other macro cells are empty, the twin's too
    integrator.set_transfer(opacity_points="0 0 150 0 255 0.8")
    twin, plain = images(scene)
    assert np.abs(twin - plain).max() <= ROUNDING
    fresh = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, oversampling=2,
                                      opacity_points="0 0 150 0 255 0.8"))
    fresh.integrator()._axis_twins = False
    assert np.abs(twin - np.asarray(mi.render(fresh))).max() <= ROUNDING


def test_twin_within_the_lookup_budget(volume):
    voxels_bytes = volume.data.size  # 8-bit: a byte a voxel (bricks pad a little more)
    tight = 0.5 * voxels_bytes / 2**30  # less than the twin's words
    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, lookup_memory=tight))
    twin, plain = images(scene)
    assert twin_axes(scene) == []  # not made: the render reads the grid as stored
    assert np.array_equal(twin, plain)


def test_twins_of_two_axes_share_the_lookup_budget(volume):
    """A budget that holds the grid's tables and one twin: the second axis's rays read the
    grid as stored (each twin counts against the budget, not only the first)."""
    integrator = mi.load_dict(volume_scene(volume, "-z", RESOLUTION)).integrator()
    tables = integrator._reads.strategy.table_bytes(integrator.grid, integrator._need)
    budget = (tables + 1.5 * axis_views.twin_bytes(integrator)) / 2**30
    scene_dict = volume_scene(volume, "-z", RESOLUTION, lookup_memory=budget)
    scene_dict["sensor_y"] = volume_scene(volume, "-y", RESOLUTION)["sensor"]
    scene = mi.load_dict(scene_dict)
    assert scene.integrator()._reads.strategy.name == integrator._reads.strategy.name
    for sensor in scene.sensors():
        mi.render(scene, sensor=sensor)
    assert twin_axes(scene) == [2]  # z first; y finds the budget taken


def test_no_twin_with_self_shadows(volume):
    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, transfer="shaded",
                                      self_shadows="exact"))
    mi.render(scene)
    assert twin_axes(scene) == []


@pytest.mark.parametrize(("directions", "expected"), [
    ([(0.0, 0.0, -1.0)] * 4, (2, 2)),
    ([(1.0, 0.0, 0.0)] * 4, (0, 0)),
    ([(0.0, 0.0, -1.0)] * 3 + [(1e-3, 0.0, -1.0)], (None, 2)),  # within AXIS_PARALLEL_COS
    ([(0.0, 1.0, 0.0)] * 3 + [(0.0, 1.0, 1e-3)], (None, 1)),
    ([(0.0, 0.0, -1.0)] * 3 + [(0.3, 0.0, -1.0)], (None, None)),  # one ray far off the axis
    ([(0.3, 0.2, -1.0)] * 4, (None, None)),
])
def test_ray_axes_holds_for_every_ray(volume, directions, expected):
    """The axis every ray runs exactly along, and the one every ray runs near: one ray
    that does not is enough to lose either (the grid is axis-aligned: world axes are its)."""
    grid = mi.load_dict(volume_scene(volume, "-z", RESOLUTION)).integrator().grid
    d = np.array(directions, np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(0.1, 0.2, 0.3), mi.Vector3f(*(mi.Float(c) for c in d.T)))
    assert grid.ray_axes(ray) == expected


def test_a_frame_reads_the_rays_axes_back_once_for_the_grid_and_its_twins(volume):
    """In a frame (mi_opacorr.ray_axes.frame) the grid's and a twin's answers come from one
    reduction, later questions from none; each answer is the grid's own (the twin runs
    along its x); outside a frame nothing is kept."""
    import drjit as dr

    from mi_opacorr import ray_axes

    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION))
    grid = scene.integrator().grid
    twin = axis_views.twin_grid(grid, 2)
    ray = mi.Ray3f(mi.Point3f(0.1, 0.2, 0.3), mi.Vector3f(0.0, 0.0, mi.Float([-1.0] * 5)))
    alone = [grid.ray_axes(ray), twin.ray_axes(ray)]
    assert alone == [(2, 2), (0, 0)]
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        with ray_axes.frame(ray):
            assert ray_axes.axes_of([grid, twin], ray) == alone
            first = len(dr.kernel_history())
            assert [grid.ray_axes(ray), twin.ray_axes(ray)] == alone
            again = len(dr.kernel_history())
        assert grid.ray_axes(ray) == alone[0]
        after = len(dr.kernel_history())
    assert again == 0 and first == after >= 1  # two grids: as many kernels as one
