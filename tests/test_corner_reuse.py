"""The tiled render's specializations to its rays. Corner reuse (:mod:`mi_opacorr.corner_cache`):
a sample in the cell its lane's previous sample read takes that sample's corner values
instead of reading them again (gray packed grids at N >= 2 seen along a grid axis); along x
a step to the next cell takes the last cell's upper face word as its lower one (the face
shift, any N). Rays exactly along a grid axis (gray) keep their two constant coordinates
out of the loop. All give the same image bit for bit; all are taken where they were measured
to pay."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from helpers import empty_cornered_raw

from mi_opacorr import corner_cache, load_volume, lookup, plans, storage, wavefront
from mi_opacorr import grid as grid_module
from mi_opacorr.grid import Grid
from mi_opacorr.volume_scenes import volume_scene

pytestmark = pytest.mark.usefixtures("llvm")  # the tiled render is the LLVM variants'

DIMS = (20, 18, 22)
RESOLUTION = (24, 20)

CONFIGURATIONS = {
    "lacroute N=1": {"correction": "lacroute", "oversampling": 1},
    "lacroute N=2": {"correction": "lacroute", "oversampling": 2},
    "newman N=3": {"correction": "newman", "oversampling": 3},
    "exact N=2 transfer function": {"correction": "exact", "oversampling": 2,
                                    "transfer_function": "window"},
    "preintegrated N=2": {"correction": "preintegrated", "oversampling": 2},
    "geometric N=2 termination": {"correction": "geometric", "oversampling": 2,
                                  "termination_threshold": 0.5, "max_value": 60.0},
    "plain words N=2": {"correction": "lacroute", "oversampling": 2, "lookup_memory": 0.0},
}


@pytest.fixture(scope="module")
def volume(tmp_path_factory):
    path = empty_cornered_raw(tmp_path_factory.mktemp("reuse"), DIMS, 23, (12, 10))
    return load_volume(path, dims=DIMS, dtype="uint8")


def images(volume, view: str, **parameters) -> tuple:
    """The image with corner reuse where the render takes it, and with it switched off
    (the grid as stored: the twins of y and z views are tests/test_axis_views.py's)."""
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, **parameters))
    scene.integrator()._axis_twins = False
    out = []
    for reuse in (True, False):
        scene.integrator()._corner_reuse = reuse
        out.append(np.asarray(mi.render(scene)))
    return tuple(out)


def render_plan(volume, view: str, fov=None, **parameters):
    """The plan the tiled render marches with for this view."""
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, fov, **parameters))
    sensor = scene.sensors()[0]
    _, _, ray, _, _ = wavefront.camera_rays(scene, sensor, 0, 1, [])
    return plans.render_plan(scene.integrator(), mi.Ray3f(ray))


#: Float32 roundings between the face shift's value and the trilinear lookup's: each
#: interpolates 7 (x first) or 4 (y and z first, then x) times, each lerp rounding at most
#: about one ulp of the values (8-bit data: below 256).
FACE_ORDER_ULPS = 16
ULP_BELOW_256 = 2.0**-16  # float32 spacing in [128, 256)

#: How far the face shift may move a pixel of these images: rounding (measured here at most
#: 1.8e-7, a float32 ulp or two of a pixel below 1), far below what a value read from the
#: wrong cell does (test_the_face_shift_reads_one_face_a_step).
IMAGE_ATOL = 1e-5


#: The face shifts of gray renders (over face words, and over the packed words' rows).
SHIFTS = (corner_cache.FACES, corner_cache.WORD_FACES)


@pytest.mark.parametrize("name", list(CONFIGURATIONS))
@pytest.mark.parametrize("view", ["+x", "-x", "-z"])
def test_reuse_keeps_the_image(volume, name, view):
    """Bit for bit where a lookup reuses the last cell's corners; along x, where the face
    shift interpolates in y and z before x, within the float rounding that reorders."""
    reused, read = images(volume, view, **CONFIGURATIONS[name])
    assert np.any(read[..., 3] > 0.1)  # the volume is in the picture
    if render_plan(volume, view, **CONFIGURATIONS[name]).reuse in SHIFTS:
        np.testing.assert_allclose(reused, read, rtol=0.0, atol=IMAGE_ATOL)
    else:
        np.testing.assert_array_equal(reused, read)


@pytest.mark.parametrize("lookup_memory, kind", [
    (None, corner_cache.FACES),  # the face words
    (0.0, corner_cache.FACES),  # 4 reads of the packed words
    (0.0, corner_cache.WORD_FACES),  # the packed words' rows, read once per word
])
def test_face_values_are_the_trilinear_lookup_within_rounding(volume, lookup_memory, kind):
    """The face shift's values (y and z first) against the trilinear lookup (x first) at
    random points: a few roundings apart, and apart (the orders do differ)."""
    budget = {} if lookup_memory is None else {"lookup_memory": lookup_memory}
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, **budget))
    assert (scene.integrator().grid.corners is None) == (lookup_memory == 0.0)
    grid = scene.integrator().grid
    words = grid.data()
    g = mi.Point3f(*(mi.Float(np.random.default_rng(5).uniform(0.0, n - 1.0, 4096))
                     for n in DIMS))
    reference = np.asarray(grid.trilinear(words, g))
    grid.cache = corner_cache.empty(kind)  # no lane has read a cell yet
    try:
        shifted = np.asarray(grid.trilinear(words, g))
    finally:
        grid.cache = None
    difference = np.abs(shifted - reference)
    assert 0.0 < difference.max() <= FACE_ORDER_ULPS * ULP_BELOW_256


def test_forced_on_an_oblique_view_too(volume, monkeypatch):
    """Reuse is exact in any view (it keys on the cell), not only where it is taken."""
    monkeypatch.setattr(Grid, "ray_axes", lambda self, ray: (None, 0))
    reused, read = images(volume, "30,20", correction="newman", oversampling=4)
    np.testing.assert_array_equal(reused, read)


@pytest.mark.parametrize("view, fov, parameters, reuse", [
    ("+x", None, {"oversampling": 2}, corner_cache.FACES),  # the face shift
    ("-x", None, {"oversampling": 1}, corner_cache.FACES),  # consecutive cells share a face
    ("+x", None, {"oversampling": 2, "lookup_memory": 0.0}, corner_cache.WORD_FACES),
    ("-y", None, {"oversampling": 5}, corner_cache.CELLS),
    ("-z", None, {"oversampling": 1}, None),  # one sample a cell, no face shared along z
    ("30,20", None, {"oversampling": 2}, None),  # lanes cross cells apart
    ("-z", 40.0, {"oversampling": 2}, None),  # perspective: rays fan out
    ("+x", None, {"oversampling": 2, "transfer": "shaded"}, None),  # in cache: float table
])
def test_reuse_is_taken_where_it_pays(volume, view, fov, parameters, reuse):
    plan = render_plan(volume, view, fov, **parameters)
    assert plan.reuse == reuse


def test_the_cell_words_reuse_the_last_cells_corners(volume):
    """A benchmark's cell words (no face read) take the last cell's corners along x: the
    same image bit for bit."""
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, oversampling=2))
    grid = scene.integrator().grid
    grid.corners = lookup.CellWords(grid.data())
    _, _, ray, _, _ = wavefront.camera_rays(scene, scene.sensors()[0], 0, 1, [])
    assert plans.render_plan(scene.integrator(), mi.Ray3f(ray)).reuse == corner_cache.CELLS
    reused = np.asarray(mi.render(scene))
    scene.integrator()._corner_reuse = False
    np.testing.assert_array_equal(reused, np.asarray(mi.render(scene)))


def test_the_face_shift_reads_one_face_a_step(volume, monkeypatch):
    """Along +x at N = 1 the render takes the face shift, and every step but a ray's first
    takes its lower face from the last cell: reading both faces instead changes nothing
    (samples at the voxel centres along x: the x fraction is 0, so the orders agree), and a
    lower face taken from the wrong side does (the test sees the shifted values)."""
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, oversampling=1))
    shifted = np.asarray(mi.render(scene))
    scene.integrator()._corner_reuse = False
    np.testing.assert_array_equal(shifted, np.asarray(mi.render(scene)))
    scene.integrator()._corner_reuse = True
    shift = corner_cache.shifted_faces

    def wrong_side(cache, x0, read):  # the last lower face where the upper one belongs
        faces, cache = shift(cache, x0, read)
        return faces, corner_cache.FaceCache(cache.x0, cache.faces[::-1])

    monkeypatch.setattr(corner_cache, "shifted_faces", wrong_side)
    assert np.abs(np.asarray(mi.render(scene)) - shifted).max() > IMAGE_ATOL


@pytest.fixture(scope="module")
def volume16(tmp_path_factory):
    """A 16-bit volume (2 values a word; no lookup tables: they are 8-bit grids')."""
    rng = np.random.default_rng(29)
    path = tmp_path_factory.mktemp("reuse16") / "volume.raw"
    (1000 + 30000 * rng.random(DIMS[::-1])).astype(np.uint16).tofile(path)
    return load_volume(path, dims=DIMS, dtype="uint16")


def word_face_images(volume, view: str, **parameters) -> list:
    """The images with the rows' words kept, without them (4 reads a face), and read."""
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, **parameters))
    out = [np.asarray(mi.render(scene))]
    scene.integrator()._row_words = False
    out.append(np.asarray(mi.render(scene)))
    scene.integrator()._corner_reuse = False
    out.append(np.asarray(mi.render(scene)))
    return out


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("view, oversampling", [("+x", 1), ("-x", 2), ("+x", 3)])
def test_the_rows_words_give_the_face_shifts_values(volume, volume16, bits, view, oversampling):
    """Without face words (16-bit data; 8-bit with no lookup memory), a lane keeps the
    words of its face's 4 rows and reads them again only where it crosses into the next
    words: the same values as 4 reads a face, so the same image bit for bit (within the
    face shift's rounding of the image that reads every corner)."""
    data = volume if bits == 8 else volume16
    parameters = {"oversampling": oversampling, "lookup_memory": 0.0}
    assert render_plan(data, view, **parameters).reuse == corner_cache.WORD_FACES
    kept, four_reads, read = word_face_images(data, view, **parameters)
    assert np.any(read[..., 3] > 0.1)
    np.testing.assert_array_equal(kept, four_reads)
    np.testing.assert_allclose(kept, read, rtol=0.0, atol=IMAGE_ATOL)


def test_16bit_face_words_take_the_face_shift(volume16):
    """16-bit data's gray renders read 64-bit face words where lookup_memory allows: along
    x the face shift over them (within rounding of the image that reads every corner)."""
    scene = mi.load_dict(volume_scene(volume16, "+x", RESOLUTION))
    assert isinstance(scene.integrator().grid.corners, lookup.FaceWords)
    assert render_plan(volume16, "+x", oversampling=2).reuse == corner_cache.FACES
    reused, read = images(volume16, "+x", oversampling=2)
    assert np.any(read[..., 3] > 0.1)
    np.testing.assert_allclose(reused, read, rtol=0.0, atol=IMAGE_ATOL)


def test_stale_row_words_are_seen(volume, monkeypatch):
    """Words kept past the x they hold (never read again after a ray's first) change the
    image: the test above sees the words a lane keeps."""
    parameters = {"oversampling": 1, "lookup_memory": 0.0}
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, **parameters))
    kept = np.asarray(mi.render(scene))
    held = corner_cache.held_words

    def stale(rows, key, read):  # the first words a lane read, for every face after
        words, _ = held(rows, dr.select(rows.key == corner_cache.NO_WORD, key, rows.key),
                        read)
        return words, corner_cache.RowWords(dr.select(rows.key == corner_cache.NO_WORD,
                                                      key, rows.key), words)

    monkeypatch.setattr(corner_cache, "held_words", stale)
    assert np.abs(np.asarray(mi.render(scene)) - kept).max() > IMAGE_ATOL


@pytest.mark.parametrize("bits, nx, shares", [
    (8, 8, True),  # linear rows of whole words
    (8, 10, False),  # rows start mid-word
    (16, 10, True),
    (32, 8, False),  # one value a word
])
def test_rows_share_words_where_every_row_starts_a_word(bits, nx, shares):
    values = np.zeros((2, 3, nx), {8: np.uint8, 16: np.uint16, 32: np.float32}[bits])
    layout = storage.Layout(bits)
    words = storage.Words(storage.pack(values, layout), layout, values.shape[::-1])
    assert words.rows_share_words == shares


def test_bricked_rows_share_words(volume, volume16):
    """Bricks: 8 values a brick row, 4 or 2 a word, whatever the grid's width (20 here)."""
    for data in (volume, volume16):
        words = mi.load_dict(volume_scene(data, "+x", RESOLUTION)).integrator().grid.data()
        assert words.bricks is not None and words.rows_share_words


@pytest.mark.parametrize("view, along", [("+x", 0), ("-y", 1), ("-z", 2), ("30,20", None)])
def test_rays_along_an_axis_keep_their_image(volume, view, along):
    """Gray renders whose rays run exactly along a grid axis take their two constant
    coordinates as they are (o + t 0 = o): the image bit for bit the same."""
    assert render_plan(volume, view, oversampling=2).along == along
    scene = mi.load_dict(volume_scene(volume, view, RESOLUTION, correction="newman",
                                      oversampling=2))
    images = []
    for specialized in (True, False):
        scene.integrator()._axis_specialized = specialized
        scene.integrator()._corner_reuse = False  # the specialization alone
        images.append(np.asarray(mi.render(scene)))
    assert np.any(images[1][..., 3] > 0.1)
    np.testing.assert_array_equal(images[0], images[1])


def test_shaded_and_perspective_renders_are_not_specialized(volume):
    assert render_plan(volume, "+x", transfer="shaded").along is None
    assert render_plan(volume, "-z", 40.0).along is None


def test_a_failed_trace_leaves_no_corner_cache(volume, monkeypatch):
    """The loop hands its corner cache to the grid while it traces; a trace that fails
    there leaves none behind, and the next render is the reference image."""
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, oversampling=2))
    scene.integrator()._frozen_march.enabled = False  # a failed recording traces once more
    reference = np.asarray(mi.render(scene))
    grid = scene.integrator().grid
    calls = []

    def fail(*args, **kwargs):
        calls.append(grid.cache is not None)  # inside the loop, with reuse
        raise RuntimeError("trace failed")

    with monkeypatch.context() as patch:
        patch.setattr(corner_cache, "shifted_faces", fail)
        with pytest.raises(RuntimeError):  # (mi.render wraps the message)
            mi.render(scene)
    assert calls == [True]
    assert grid.cache is None
    np.testing.assert_array_equal(np.asarray(mi.render(scene)), reference)


@pytest.fixture
def out_of_cache(monkeypatch):
    """Shaded packed grids read their lookup tables, not the in-cache float table."""
    monkeypatch.setattr(grid_module, "IN_CACHE_TABLE_BYTES", 0)


@pytest.mark.parametrize("view, parameters, reuse", [
    ("+x", {"oversampling": 2}, corner_cache.SHADED_FACES),
    ("-x", {"oversampling": 1}, corner_cache.SHADED_FACES),
    ("-z", {"oversampling": 2}, corner_cache.SHADED_CELLS),  # along z: the last cell's
    ("-z", {"oversampling": 1}, None),  # one sample a cell
    ("30,20", {"oversampling": 2}, None),  # lanes enter new cells apart
    ("+x", {"oversampling": 2, "gradient": "sample"}, None),  # lookups off the sample
    ("+x", {"oversampling": 2, "lookup_memory": 0.0}, corner_cache.SHADED_CELLS),  # no words
])
def test_shaded_face_shift_is_taken_along_x(volume, out_of_cache, view, parameters, reuse):
    plan = render_plan(volume, view, transfer="shaded", **parameters)
    assert plan.reuse == reuse


@pytest.mark.parametrize("view", ["+x", "-x"])
@pytest.mark.parametrize("oversampling", [1, 3])
def test_shaded_face_shift_keeps_the_image(volume, out_of_cache, view, oversampling):
    """Values and gradients on the faces, y and z before x: within rounding of the image
    that reads every corner (bit for bit at N = 1, where the x fraction is 0)."""
    reused, read = images(volume, view, transfer="shaded", oversampling=oversampling)
    assert np.any(read[..., 3] > 0.1)
    np.testing.assert_allclose(reused, read, rtol=0.0, atol=IMAGE_ATOL)
    assert np.abs(reused - read).max() > 0.0 or oversampling == 1


@pytest.mark.parametrize("view, parameters, reuse", [
    ("-z", {"oversampling": 2}, corner_cache.SHADED_CELLS),
    ("30,20", {"oversampling": 5}, corner_cache.SHADED_CELLS),  # any view at N >= 5
    ("30,20", {"oversampling": 2}, None),  # lanes enter new cells apart
    ("+x", {"oversampling": 3}, corner_cache.SHADED_CELLS),  # no face words either
    ("-z", {"oversampling": 1}, None),  # one sample a cell
    ("-z", {"oversampling": 2, "gradient": "sample"}, None),
])
def test_shaded_cells_without_gradient_words(volume, out_of_cache, view, parameters, reuse):
    plan = render_plan(volume, view, transfer="shaded", lookup_memory=0.0, **parameters)
    assert plan.reuse == reuse


@pytest.mark.parametrize("view, oversampling, lookup_memory", [
    ("-z", 2, 0.0), ("+y", 2, 0.0), ("-z", 5, 0.0), ("30,20", 5, 0.0),
    ("-z", 2, None), ("+y", 5, None),  # with the gradient words
])
def test_shaded_cells_keep_the_image(volume, out_of_cache, view, oversampling, lookup_memory):
    """The last cell's values and differences are the ones a lookup would read: the same
    image bit for bit."""
    memory = {} if lookup_memory is None else {"lookup_memory": lookup_memory}
    assert render_plan(volume, view, transfer="shaded", oversampling=oversampling,
                       **memory).reuse == corner_cache.SHADED_CELLS
    reused, read = images(volume, view, transfer="shaded", oversampling=oversampling,
                          **memory)
    assert np.any(read[..., 3] > 0.1)
    np.testing.assert_array_equal(reused, read)


def test_stale_shaded_cells_are_seen(volume, out_of_cache, monkeypatch):
    """A cache that never reads again after a lane's first cell changes the image: the test
    above sees the cached columns."""
    scene = mi.load_dict(volume_scene(volume, "-z", RESOLUTION, transfer="shaded",
                                      oversampling=2, lookup_memory=0.0))
    kept = np.asarray(mi.render(scene))
    cached = corner_cache.cached_corners

    def stale(cache, lower, fetch):  # keep the first cell's key once a lane has one
        first = cache.key[0] < 0.0
        key = [dr.select(first, lo, k) for lo, k in zip(lower, cache.key, strict=True)]
        values, _ = cached(cache, key, fetch)
        return values, corner_cache.CellCache(key, values)

    monkeypatch.setattr(corner_cache, "cached_corners", stale)
    assert np.abs(np.asarray(mi.render(scene)) - kept).max() > IMAGE_ATOL


def test_shaded_face_values_are_the_corner_gradients_within_rounding(volume, out_of_cache):
    scene = mi.load_dict(volume_scene(volume, "+x", RESOLUTION, transfer="shaded"))
    integrator = scene.integrator()
    grid, stored = integrator.grid, integrator._packed
    words = grid.data()
    g = mi.Point3f(*(mi.Float(np.random.default_rng(7).uniform(0.0, n - 1.0, 4096))
                     for n in DIMS))
    reference = [np.asarray(c) for c in grid.corner_gradients(words, g, stored)]
    grid.cache = corner_cache.empty(corner_cache.SHADED_FACES)
    try:
        shifted = [np.asarray(c) for c in grid.corner_gradients(words, g, stored)]
    finally:
        grid.cache = None
    for column, (got, want) in enumerate(zip(shifted, reference, strict=True)):
        difference = np.abs(got - want)
        assert 0.0 < difference.max() <= FACE_ORDER_ULPS * ULP_BELOW_256, column
