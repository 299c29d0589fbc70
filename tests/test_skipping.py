"""Lossless empty-space skipping: the image is bit for bit the plain march's, for every
correction, N, lighting model, jitter and transfer function; the macro cells' value ranges
cover every sample; skipping turns itself off where it cannot pay or is not lossless."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import render, scene_dict, volume_dict

from mi_opacorr import load_volume
from mi_opacorr.empty_space import empty_distances, visible_box
from mi_opacorr.grid import MACRO_APRON, MACRO_CELL, macro_ranges
from mi_opacorr.transfer import TransferFunction, table_zero_opacity, zero_opacity
from mi_opacorr.volume_scenes import volume_scene

LIGHT = [0.3, -0.5, -1.0]
WINDOW = "60 0 200 0.9"


@pytest.fixture
def sparse(write_grid, rng):
    """Mostly air: random values in two blobs, zero elsewhere (many empty macro cells)."""
    data = np.zeros((24, 20, 28), np.float32)
    data[3:9, 4:12, 5:15] = rng.random((6, 8, 10)) * 255.0
    data[14:22, 10:18, 16:26] = rng.random((8, 8, 10)) * 120.0  # below the window's start
    return write_grid(data)


def both(path, **kw) -> tuple[np.ndarray, np.ndarray, object]:
    images, scenes = [], []
    for skipping in (False, True):
        spec = scene_dict(volume_dict(path), width=24, height=20, empty_space_skipping=skipping,
                          **kw)
        spec["light"] = {"type": "directional", "direction": LIGHT}
        scene = mi.load_dict(spec)
        scenes.append(scene)
        images.append(render(scene))
    return images[0], images[1], scenes[1].integrator()


@pytest.mark.parametrize("mode", ["none", "lacroute", "newman", "exact", "geometric"])
@pytest.mark.parametrize("n", [1, 3])
@pytest.mark.parametrize("tf", [{}, {"opacity_points": WINDOW}])
def test_skipping_is_bit_for_bit(llvm, sparse, mode, n, tf):
    plain, skipped, integrator = both(sparse, correction=mode, oversampling=n, **tf)
    assert integrator._plan.skip is not None and integrator._plan.skip.fraction > 0.3
    assert plain[..., 3].max() > 0.1
    np.testing.assert_array_equal(skipped, plain)


@pytest.mark.parametrize("extra", [{"transfer": "shaded"}, {"jitter": True},
                                   {"termination_threshold": 1.0},
                                   {"transfer": "shaded", "color_points": "0 1 0 0 255 0 0 1"}])
def test_skipping_is_bit_for_bit_shaded_jittered(llvm, sparse, extra):
    plain, skipped, _ = both(sparse, correction="lacroute", oversampling=2,
                             opacity_points=WINDOW, **extra)
    np.testing.assert_array_equal(skipped, plain)


def test_macro_ranges_cover_every_sample(rng):
    values = rng.random((13, 17, 21))
    lo, hi = macro_ranges(values)
    for cell in np.ndindex(lo.shape):
        window = tuple(slice(max(c * MACRO_CELL - MACRO_APRON, 0),
                             min((c + 1) * MACRO_CELL + MACRO_APRON, n))
                       for c, n in zip(cell, values.shape, strict=True))
        assert lo[cell] == values[window].min() and hi[cell] == values[window].max()


def test_zero_opacity_ranges():
    tf = TransferFunction(((0.0, 0.0), (50.0, 0.0), (60.0, 0.5), (70.0, 0.0), (255.0, 0.0)))
    lo = np.array([0.0, 0.0, 55.0, 71.0, 0.0])
    hi = np.array([49.0, 50.0, 56.0, 255.0, 255.0])
    np.testing.assert_array_equal(zero_opacity(tf, 255.0, lo, hi),
                                  [True, True, False, True, False])
    eq7 = zero_opacity(TransferFunction(), 255.0, np.array([-5.0, 0.0]), np.array([0.0, 1.0]))
    np.testing.assert_array_equal(eq7, [True, False])


def table_lookup_f32(table: np.ndarray, low: float, high: float, values: np.ndarray):
    """The dynamic kernels' table lookup in float32 (classification.lookup's arithmetic)."""
    size = len(table)
    v = values.astype(np.float32)
    x = np.clip((v - np.float32(low)) * np.float32((size - 1) / (high - low)), 0.0, size - 1.0)
    i = np.minimum(x.astype(np.int64), size - 2)
    f = (x - i).astype(np.float32)
    return table[i] + f * (table[i + 1] - table[i])


def test_table_zero_opacity_is_sound(rng):
    """A cell called empty reads opacity 0 from the table at every value of its range
    (dense float32 lookups); cells well inside a zero run are called empty."""
    low, high = -3.0, 250.0
    table = np.zeros(4096, np.float32)
    for start in rng.integers(0, 4000, 12):
        table[start:start + rng.integers(1, 60)] = rng.random() * 0.8 + 0.01
    lo = rng.uniform(low, high, 5000)
    hi = np.minimum(lo + rng.exponential(3.0, 5000), high)
    empty = table_zero_opacity(table, low, high, lo, hi)
    for k in np.flatnonzero(empty):
        values = np.concatenate([np.linspace(lo[k], hi[k], 257), [lo[k], hi[k]]])
        assert table_lookup_f32(table, low, high, values).max() == 0.0, (lo[k], hi[k])
    knot = (lo - low) * (4095 / (high - low))
    last = (hi - low) * (4095 / (high - low))
    inside = np.array([table[max(int(a) - 3, 0):int(b) + 4].max() == 0.0
                       for a, b in zip(knot, last, strict=True)])
    assert inside.sum() > 1000 and np.all(empty[inside])


@pytest.mark.parametrize("transfer", ["gray", "shaded"])
def test_dynamic_skipping_is_bit_for_bit_and_keeps_its_kernel(llvm, sparse, transfer):
    """``dynamic``: the cells under the opacity table and the visible box are kernel inputs:
    a new transfer function moves them (here the box and the skipped fraction change) with
    no new kernel, and the image stays the unskipped dynamic render's bit for bit."""
    functions = [WINDOW, "0 0 130 0 200 0.9", "0 0.2 255 0.8"]  # the second blob clear
    scenes = {}
    for skipping in (False, True):
        spec = scene_dict(volume_dict(sparse), width=24, height=20, dynamic=True,
                          correction="lacroute", oversampling=2, transfer=transfer,
                          empty_space_skipping=skipping, opacity_points=functions[0])
        spec["light"] = {"type": "directional", "direction": LIGHT}
        scenes[skipping] = mi.load_dict(spec)
        render(scenes[skipping])  # traced and compiled
    fractions = []
    for points in functions:
        for scene in scenes.values():
            scene.integrator().set_transfer(opacity_points=points)
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
            dr.kernel_history()
            skipped = render(scenes[True])
            history = dr.kernel_history()
        assert [k for k in history if "cache_hit" in k and not k["cache_hit"]] == [], points
        np.testing.assert_array_equal(skipped, render(scenes[False]))
        fractions.append(scenes[True].integrator()._plan.skip.fraction)
    assert fractions[0] > 0.3 and fractions[2] == 0.0 and len(set(fractions)) == 3


def test_skipping_turns_itself_off(llvm, write_grid, sparse, rng):
    dense = write_grid((rng.random((16, 16, 16)) * 200.0 + 1.0).astype(np.float32))
    off = mi.load_dict(scene_dict(volume_dict(dense))).integrator()
    assert off._plan.skip is None  # no empty cell: the plain kernel
    pre = mi.load_dict(scene_dict(volume_dict(sparse), correction="preintegrated",
                                  oversampling=2)).integrator()
    assert pre._plan.skip is None  # segments carry their front value across cells
    on = mi.load_dict(scene_dict(volume_dict(sparse))).integrator()
    assert on._plan.skip is not None


def test_macro_grid_follows_the_transfer_function(llvm, sparse):
    scene = mi.load_dict(scene_dict(volume_dict(sparse), correction="lacroute",
                                    oversampling=2, opacity_points=WINDOW))
    assert scene.integrator()._plan.skip.fraction > 0.3
    params = mi.traverse(scene)
    params["integrator.opacity_values"] = mi.Float([0.3, 0.9])  # air is no longer clear
    params.update()
    assert scene.integrator()._plan.skip is None
    fresh = mi.load_dict(scene_dict(volume_dict(sparse), correction="lacroute",
                                    oversampling=2, opacity_points="60 0.3 200 0.9",
                                    empty_space_skipping=False))
    # float32 control values round-tripped through traverse: equal to a float32 ulp
    np.testing.assert_allclose(render(scene), render(fresh), atol=1e-6)


def chebyshev_distances(empty: np.ndarray, cap: int) -> np.ndarray:
    """Brute force: each cell's Chebyshev distance to the nearest cell that is not empty."""
    occupied = np.argwhere(~empty)
    out = np.full(empty.shape, cap, np.int64)
    for cell in np.ndindex(empty.shape):
        if len(occupied):
            out[cell] = min(cap, int(np.abs(occupied - np.array(cell)).max(axis=1).min()))
    return out


@pytest.mark.parametrize("fill", [0.02, 0.2, 0.0])
def test_empty_distances_are_the_chebyshev_distances(rng, fill):
    empty = rng.random((7, 9, 11)) >= fill
    for cap in (1, 3, 64):
        np.testing.assert_array_equal(empty_distances(empty, cap),
                                      chebyshev_distances(empty, cap), err_msg=f"cap {cap}")


def test_visible_box_bounds_the_cells_that_are_not_empty():
    empty = np.ones((4, 5, 6), bool)  # 8^3 cells [cz, cy, cx] of a 45 x 40 x 30 grid
    assert visible_box(empty, 8, (45, 40, 30)) == ((0.0,) * 3, (-1.0,) * 3)
    empty[1, 2, 3] = empty[2, 3, 1] = False
    lo, hi = visible_box(empty, 8, (45, 40, 30))
    assert lo == (1 * 8 - 0.5, 2 * 8 - 0.5, 1 * 8 - 0.5)
    assert hi == (4 * 8 - 0.5, 4 * 8 - 0.5, 3 * 8 - 0.5)
    empty[0, 0, 0] = empty[3, 4, 5] = False  # the whole box: nothing to clip
    assert visible_box(empty, 8, (45, 40, 30)) is None


@pytest.fixture(scope="module")
def island(tmp_path_factory):
    """A 64^3 8-bit volume of air around one small dense island off centre: rays clipped to
    its box, cubes of empty cells up to 6 cells wide around it."""
    rng = np.random.default_rng(3535)
    data = np.zeros((64, 64, 64), np.uint8)
    data[38:47, 20:30, 41:52] = (60 + 190 * rng.random((9, 10, 11))).astype(np.uint8)
    path = tmp_path_factory.mktemp("island") / "island.raw"
    data.tofile(path)
    return load_volume(path, dims=(64, 64, 64), dtype="uint8")


@pytest.mark.parametrize("view", ["-z", "+x", "30,20"])
@pytest.mark.parametrize("extra", [{"correction": "lacroute", "oversampling": 2},
                                   {"correction": "newman", "oversampling": 5},
                                   {"correction": "lacroute", "oversampling": 1,
                                    "transfer": "shaded"},
                                   {"correction": "exact", "oversampling": 3, "jitter": True}])
def test_the_ray_clip_and_the_cubes_are_bit_for_bit(llvm, island, view, extra):
    images = []
    for skipping in (False, True):
        scene = mi.load_dict(volume_scene(island, view, (24, 20), empty_space_skipping=skipping,
                                          **extra))
        images.append(np.asarray(mi.render(scene)))
    plan = scene.integrator()._plan
    assert plan.visible is not None and plan.skip is not None
    assert plan.skip.distances.max() >= 4  # skips across cubes, not single cells
    assert images[0][..., 3].max() > 0.2
    np.testing.assert_array_equal(images[1], images[0])


def test_an_empty_volume_marches_no_step(llvm, tmp_path):
    path = tmp_path / "air.raw"
    np.zeros((32, 32, 32), np.uint8).tofile(path)
    volume = load_volume(path, dims=(32, 32, 32), dtype="uint8")
    scene = mi.load_dict(volume_scene(volume, "30,20", (16, 16), oversampling=2))
    assert scene.integrator()._plan.visible == ((0.0,) * 3, (-1.0,) * 3)
    np.testing.assert_array_equal(np.asarray(mi.render(scene)), 0.0)


@pytest.fixture(scope="module")
def walls(tmp_path_factory):
    """A 32^3 8-bit volume of air with one-voxel walls on the voxel layers either side of
    macro-cell faces (x = 7 and 8, y = 16, z = 23) and single voxels at cell corners: a
    cell's apron must cover the layer past its face, or the skips drop samples that read it."""
    data = np.zeros((32, 32, 32), np.uint8)  # [z, y, x]
    data[4:20, 6:26, 7] = 200
    data[12:28, 3:14, 8] = 120
    data[20:30, 16, 10:30] = 180
    data[23, 18:31, 2:20] = 90
    for z, y, x in [(15, 15, 15), (16, 24, 23), (7, 8, 24), (24, 7, 7)]:
        data[z, y, x] = 255
    path = tmp_path_factory.mktemp("walls") / "walls.raw"
    data.tofile(path)
    return load_volume(path, dims=(32, 32, 32), dtype="uint8")


@pytest.mark.parametrize("view", ["-z", "+x", "-125,-35"])
@pytest.mark.parametrize("extra", [{"oversampling": 3},
                                   {"oversampling": 2, "transfer": "shaded"}])
def test_the_apron_covers_the_layers_past_a_cells_faces(llvm, walls, monkeypatch, view,
                                                       extra):
    """Skips beside thin walls and single voxels on cell faces (forced on: the walls leave
    few cells empty): the image is the plain march's bit for bit (with MACRO_APRON = 0 it
    is not: the skips step over samples whose trilinear corners lie on the next cell's
    first layer)."""
    from mi_opacorr import plans
    monkeypatch.setattr(plans, "skipping_pays",
                        lambda integrator, macro: plans.every_view(True))
    images = []
    for skipping in (False, True):
        scene = mi.load_dict(volume_scene(walls, view, (40, 36), empty_space_skipping=skipping,
                                          correction="lacroute", **extra))
        images.append(np.asarray(mi.render(scene)))
    assert scene.integrator()._plan.skip is not None
    assert images[0][..., 3].max() > 0.1
    np.testing.assert_array_equal(images[1], images[0])


@pytest.mark.parametrize(("transfer", "n"), [("gray", 1), ("shaded", 2)])
def test_the_branched_step_is_taken_near_an_axis_and_bit_for_bit(llvm, island, monkeypatch,
                                                                 transfer, n):
    """Skipping rays along an axis read a step's samples inside a branch (the plan says so;
    oblique rays do not); the image is the unbranched step's bit for bit."""
    from mi_opacorr import march
    traced = []
    branched = march.branched_voxel_step
    monkeypatch.setattr(march, "branched_voxel_step",
                        lambda *args: traced.append(1) or branched(*args))
    for view, expected in (("-z", True), ("+x", True), ("30,20", False)):
        scene = mi.load_dict(volume_scene(island, view, (24, 20), correction="lacroute",
                                          oversampling=n, transfer=transfer))
        integrator = scene.integrator()
        images = []
        for branch in (False, True):
            integrator._branch_skips = branch
            traced.clear()
            images.append(np.asarray(mi.render(scene)))
            assert bool(traced) == (branch and expected), (view, branch)
        assert images[0][..., 3].max() > 0.2
        np.testing.assert_array_equal(images[1], images[0])


@pytest.fixture(scope="module")
def long_rows(tmp_path_factory):
    """A 8-bit volume 150 voxels long in x (38 cells: rows of two words) and 72 in y, with
    islands in both words of a row, one on the words' border (cells 31 and 32) and thin
    walls on cell faces: runs of empty cells that end inside a word, at its end and at
    the volume's."""
    rng = np.random.default_rng(3536)
    data = np.zeros((40, 72, 150), np.uint8)  # [z, y, x]
    data[8:20, 10:30, 20:40] = (60 + 190 * rng.random((12, 20, 20))).astype(np.uint8)
    data[5:30, 40:60, 124:131] = (40 + 200 * rng.random((25, 20, 7))).astype(np.uint8)
    data[10:36, 30:50, 127:129] = 200  # cells 31 and 32 of x
    data[22:24, 5:70, 60:100] = 90
    data[2:38, 62, 3:147] = 150
    path = tmp_path_factory.mktemp("long_rows") / "long_rows.raw"
    data.tofile(path)
    return load_volume(path, dims=(150, 72, 40), dtype="uint8")


def test_row_words_are_the_cells_not_empty(llvm, rng):
    from mi_opacorr.empty_space import ROW_WORD_CELLS, MacroGrid
    empty = rng.random((5, 7, 38)) < 0.6  # [cz, cy, cx]
    macro = MacroGrid(empty)
    for axis in range(3):
        words = np.asarray(macro.row_words(axis)).astype(np.uint32)
        per_row = macro.words_per_row(axis)
        bits = np.unpackbits(words.view(np.uint8), bitorder="little")
        cells = bits.reshape(-1, per_row * ROW_WORD_CELLS)[:, :macro.dims[axis]]
        occupied = np.moveaxis(~empty, 2 - axis, -1).reshape(cells.shape)
        np.testing.assert_array_equal(cells, occupied)


@pytest.mark.parametrize("view", ["+x", "-x", "+y", "-y", "+z", "-z"])
@pytest.mark.parametrize(("transfer", "n", "twins"), [("gray", 1, True), ("gray", 3, True),
                                                      ("shaded", 2, True),
                                                      ("gray", 2, False)])
def test_the_row_and_gated_lookups_are_bit_for_bit(llvm, long_rows, monkeypatch, view,
                                                   transfer, n, twins):
    """Rays exactly along an axis, either way, skip by their row's bits (the plan says so:
    the row lookup is traced), rays near it look the cube up once a cell, the others every
    step: the same image as the plain march's, bit for bit. ``twins`` off: y and z views
    march the grid as stored, along its y and z rows (as grids too large for twins do)."""
    from mi_opacorr import march, plans
    monkeypatch.setattr(plans, "skipping_pays",
                        lambda integrator, macro: plans.every_view(True))
    traced = []
    rows = march.row_skips
    monkeypatch.setattr(march, "row_skips",
                        lambda *args: traced.append(args[0].skip_axis) or rows(*args))
    scene = mi.load_dict(volume_scene(long_rows, view, (20, 18), correction="lacroute",
                                      oversampling=n, transfer=transfer,
                                      termination_threshold=1.0))
    integrator = scene.integrator()
    integrator._axis_twins = twins
    assert integrator._plan.skip is not None
    images = {}
    for name, row, gated, skip in (("rows", True, True, True), ("gated", False, True, True),
                                   ("every step", False, False, True),
                                   ("plain", False, False, False)):
        integrator._row_skips, integrator._gated_skips = row, gated
        if not skip:
            integrator._plan.skip = None
            integrator._axis_views.transfer_changed(integrator)
        traced.clear()
        images[name] = np.asarray(mi.render(scene))
        assert bool(traced) == (name == "rows"), (view, name)
        if traced:  # the rows the rays run along: x in a twin, else the view's own axis
            assert set(traced) == {0 if twins else "xyz".index(view[1])}, (view, traced)
    assert images["plain"][..., 3].max() > 0.2
    for name in ("rows", "gated", "every step"):
        np.testing.assert_array_equal(images[name], images["plain"], err_msg=name)
