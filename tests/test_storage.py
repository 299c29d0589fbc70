"""Storage in the data's own type (issue 18): packed words, the opacorr_grid plugin, gradients
on the fly. References: the values themselves (storage is lossless), and the float32
gridvolume path rendering the same scene (images must be bit-identical)."""

from __future__ import annotations

import re

import drjit as dr
import mitsuba as mi
import nrrd
import numpy as np
import pytest
from helpers import kernel_ir, march_kernel

from mi_opacorr import grid, lookup, storage
from mi_opacorr.scenefiles import SceneError, load_scene
from mi_opacorr.volume_io import Volume, load_volume
from mi_opacorr.volume_scenes import scene_xml, volume_scene
from mi_opacorr.volumes import write_vol

SHAPE = (9, 10, 13)  # z, y, x: 1170 voxels, not a multiple of 4 (a partly filled last word)


def grids(rng) -> dict:
    """One grid per layout the storage picks, with the layout it must pick."""
    return {
        "uint8": (rng.integers(0, 256, SHAPE).astype(np.uint8), storage.Layout(8)),
        "int16 CT": (rng.integers(-1024, 3072, SHAPE).astype(np.int16),
                     storage.Layout(16, -1024.0)),
        "uint16": (rng.integers(0, 65536, SHAPE).astype(np.uint16), storage.Layout(16)),
        "int16 narrow": (rng.integers(-100, 100, SHAPE).astype(np.int16),
                         storage.Layout(8, -100.0)),
        "integral float": (rng.integers(0, 256, SHAPE).astype(np.float32), storage.Layout(8)),
        "float": (rng.random(SHAPE).astype(np.float32), storage.Layout(32)),
        "int32 wide": (rng.integers(-2**20, 2**20, SHAPE).astype(np.int32),
                       storage.Layout(32)),
    }


def with_extremes(values: np.ndarray, layout: storage.Layout) -> np.ndarray:
    """Pin the minimum and maximum the layouts above are chosen by (random draws may miss)."""
    values = values.copy()
    if layout.bits < 32 and values.dtype.kind in "iu":
        info = np.iinfo(values.dtype)
        low = layout.offset if layout.offset else 0
        high = min(low + 2**layout.bits - 1, info.max)
        values.flat[0], values.flat[-1] = low, high
    return values


def test_layout_is_the_smallest_lossless_one(rng):
    for name, (values, want) in grids(rng).items():
        assert storage.layout_for(with_extremes(values, want)) == want, name


def test_pack_and_unpack_are_lossless(rng):
    for name, (values, _) in grids(rng).items():
        layout = storage.layout_for(values)
        words = storage.pack(values, layout)
        assert words.dtype == np.uint32 and words.size == -(-values.size // layout.per_word)
        got = storage.unpack(words, layout, values.size)
        np.testing.assert_array_equal(got, values.astype(np.float32).ravel(), err_msg=name)
        np.testing.assert_array_equal(storage.stored_values(words, layout, values.size),
                                      values.astype(np.float32).ravel(), err_msg=name)


def test_device_fetch_reads_every_voxel(llvm, rng):
    for name, (values, _) in grids(rng).items():
        layout = storage.layout_for(values)
        words = storage.Words(storage.pack(values, layout), layout, values.shape[::-1])
        got = np.asarray(words.fetch(dr.arange(mi.UInt32, values.size)))
        np.testing.assert_array_equal(got, values.astype(np.float32).ravel(), err_msg=name)


def test_packing_ranges_for_every_row_count(rng):
    """The ranges taken while packing one brick row at a time (each row's cells finished when
    the next row's first slices arrive) equal numpy's, for one row, whole rows and a thin
    last row."""
    layout = storage.Layout(8)
    for depth in (1, 3, 4, 5, 8, 9, 16, 17, 26):
        values = rng.integers(0, 256, (depth, 11, 9)).astype(np.uint8)
        bx, by, bz = storage.brick_counts(values.shape[::-1])
        lanes = np.zeros(bx * by * bz * storage.BRICK**3, np.uint8)
        ranges = storage.pack_bricks(values, layout, lanes)
        for got, want in zip(ranges, storage.macro_ranges(values), strict=True):
            np.testing.assert_array_equal(got, want, err_msg=f"depth {depth}")

def test_bricks_round_trip_with_their_ranges_and_histogram(rng):
    """Bricked lanes hold every voxel (padding aside); the macro-cell ranges taken while
    packing and the histogram counted from the bricks equal numpy's of the plain grid."""
    for name, (values, layout) in grids(rng).items():
        if layout.bits == 32:
            continue
        values = with_extremes(values, layout)
        resolution = values.shape[::-1]
        bx, by, bz = storage.brick_counts(resolution)
        lanes = np.zeros(bx * by * bz * storage.BRICK**3, layout.lane_type)
        ranges = storage.pack_bricks(values, layout, lanes)
        np.testing.assert_array_equal(storage.unbrick(lanes, layout, resolution), values,
                                      err_msg=name)
        for got, want in zip(ranges, storage.macro_ranges(values), strict=True):
            np.testing.assert_array_equal(got, want, err_msg=name)
        stored = (values.astype(np.int64) - int(layout.offset)).ravel()
        np.testing.assert_array_equal(storage.brick_histogram(lanes, layout, resolution),
                                      np.bincount(stored, minlength=2**layout.bits))


def test_bricked_reads_return_every_voxel(llvm, rng):
    values = rng.integers(0, 256, SHAPE).astype(np.uint8)
    grid = mi.load_dict(Volume(values).plugin_dict())
    words = grid.words
    assert words.bricks == storage.brick_counts(values.shape[::-1])
    k, j, i = (mi.UInt32(a.ravel().astype(np.uint32))
               for a in np.meshgrid(*map(np.arange, values.shape), indexing="ij"))
    index = words.address(0, i) + words.address(1, j) + words.address(2, k)
    np.testing.assert_array_equal(np.asarray(words.fetch(index)), values.ravel())


def test_mapped_files_pack_like_arrays(llvm, rng, tmp_path):
    """load_volume(mapped=True) keeps a .vol on disk (np.memmap) and packs it slab by slab
    into the same words as the array in memory."""
    values = rng.integers(0, 256, (20, 11, 13)).astype(np.uint8)
    write_vol(tmp_path / "a.vol", values, uint8=True)
    mapped = load_volume(tmp_path / "a.vol", mapped=True)
    assert isinstance(mapped.data, np.memmap)
    assert not isinstance(load_volume(tmp_path / "a.vol").data, np.memmap)
    got, want = mapped.plugin_dict(), Volume(values).plugin_dict()
    for key in ("words", "range_low", "range_high"):
        np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), key)


def test_an_8bit_grid_takes_one_byte_a_voxel(llvm, rng, monkeypatch):
    """1 byte a voxel, plus the lookup tables that fit lookup_memory: shaded, 4 bytes of
    stored gradients first, then 4 of face words; gray, the face words (N >= 2) or 8 of cell
    words (N = 1); for 16-bit data the gray face words (8 bytes a voxel) in cache; none
    for a budget of 0. The float32 path's 16-byte table only in cache (checked last)."""
    data = rng.integers(0, 256, (16, 16, 16)).astype(np.uint8)
    in_cache = grid.IN_CACHE_TABLE_BYTES
    monkeypatch.setattr(grid, "IN_CACHE_TABLE_BYTES", 0)  # out of cache, as at real sizes

    def integrator(values, **props):
        return mi.load_dict({"type": "opacorr", "volume": Volume(values).plugin_dict(),
                             "transfer": "shaded", **props})

    def tables(it) -> tuple:
        corners = None if it.grid.corners is None else it.grid.corners.table
        return tuple(None if t is None else dr.width(t) for t in (corners, it._packed))

    full = integrator(data)
    assert full.grid.compact
    assert full.volume.words.nbytes == data.size  # 16^3: whole bricks, no padding
    assert tables(full) == (data.size, data.size)  # a face word and a difference word a voxel
    gib = data.size / 2**30  # a byte a voxel
    assert tables(integrator(data, lookup_memory=4 * gib)) == (None, data.size)
    assert tables(integrator(data, lookup_memory=7.9 * gib)) == (None, data.size)
    assert tables(integrator(data, lookup_memory=8 * gib)) == (data.size, data.size)
    assert tables(integrator(data, lookup_memory=3.9 * gib)) == (None, None)
    gray = {"transfer": "gray", "oversampling": 2}  # gray at N >= 2: the face words
    assert tables(integrator(data, **gray, lookup_memory=4 * gib)) == (data.size, None)
    assert tables(integrator(data, **gray, lookup_memory=3.9 * gib)) == (None, None)
    gray["oversampling"] = 1  # gray at N = 1: the face words too
    assert isinstance(integrator(data, **gray).grid.corners, lookup.FaceWords)
    assert tables(integrator(data, **gray, lookup_memory=4 * gib)) == (data.size, None)
    assert tables(integrator(data, **gray, lookup_memory=3.9 * gib)) == (None, None)
    assert isinstance(full.grid.corners, lookup.FaceWords)  # shaded: the face words
    wide = data.astype(np.uint16) * 256  # 16-bit: the 64-bit face words of gray renders,
    assert tables(integrator(wide)) == (None, None)  # in cache only; shaded: none
    assert tables(integrator(wide, **gray)) == (None, None)
    monkeypatch.setattr(grid, "IN_CACHE_TABLE_BYTES", in_cache)
    assert tables(integrator(wide, **gray)) == (wide.size, None)
    assert tables(integrator(wide, **gray, lookup_memory=7.9 * gib)) == (None, None)
    cached = integrator(data)  # 64 KiB of float table: in cache, the fastest there
    assert cached.grid.float_table and tables(cached) == (None, 4 * data.size)
    assert not integrator(data, lookup_memory=15.9 * gib).grid.float_table  # over budget


CONFIGS = [
    {"correction": "lacroute", "oversampling": 3},
    {"correction": "newman", "oversampling": 2, "transfer": "shaded"},
    {"correction": "lacroute", "oversampling": 2, "transfer": "shaded", "lookup_memory": 0.0},
    {"correction": "none", "oversampling": 2, "lookup_memory": 0.0},
    # the sample scheme's six extra lookups a sample (the correction does not touch the
    # reads: the cheapest one keeps its kernel's compile short on an empty cache)
    {"correction": "none", "oversampling": 2, "transfer": "shaded", "gradient": "sample"},
    {"correction": "geometric", "oversampling": 4, "transfer_function": "window"},
    {"correction": "preintegrated", "oversampling": 1},
]


@pytest.mark.parametrize("config", CONFIGS, ids=lambda c: "-".join(map(str, c.values())))
def test_packed_grid_renders_the_float32_image_bit_for_bit(llvm, rng, config):
    for name, (values, _) in grids(rng).items():
        volume = Volume(values, spacing=(1.0, 1.5, 0.75))
        images = []
        for compact in (False, True):
            scene = volume_scene(volume, "30,20", (24, 24), **config)
            scene["integrator"]["volume"] = volume.plugin_dict(compact=compact)
            images.append(np.asarray(mi.render(mi.load_dict(scene))))
        assert images[0].max() > 0.0, name
        np.testing.assert_array_equal(images[1], images[0], err_msg=name)


@pytest.mark.parametrize("config", CONFIGS[:3], ids=["gray", "shaded", "shaded by rows"])
def test_64bit_storage_indices_render_the_same_image(llvm, rng, monkeypatch, config):
    """Grids of more than 2^32 stored elements (8-bit 2048^3) index their words in 64 bits:
    forced on small grids, the images are the 32-bit path's, bit for bit."""
    for name, (values, _) in grids(rng).items():
        volume = Volume(values, spacing=(1.0, 1.5, 0.75))
        images = []
        for threshold in (storage.WIDE_INDEX_LANES, 0):
            monkeypatch.setattr(storage, "WIDE_INDEX_LANES", threshold)
            scene = mi.load_dict(volume_scene(volume, "30,20", (24, 24), **config))
            assert scene.integrator().volume.words.wide == (threshold == 0)
            images.append(np.asarray(mi.render(scene)))
        assert images[0].max() > 0.0, name
        np.testing.assert_array_equal(images[1], images[0], err_msg=name)


#: lookup_memory in bytes a stored voxel: none, the gradient words alone, both tables; and
#: the float32 path's table, taken in cache (grid.IN_CACHE_TABLE_BYTES) within the budget.
MEMORIES = {"on the fly": 0, "gradients": 4, "gradients and faces": 8, "float table": 16}


@pytest.mark.parametrize("memory", MEMORIES.values(), ids=MEMORIES.keys())
@pytest.mark.parametrize("shape", [SHAPE, (1, 2, 7)], ids=["9x10x13", "flat 1x2x7"])
def test_packed_gradients_equal_the_table(llvm, rng, monkeypatch, memory, shape):
    """The grid scheme's value and world gradient from packed 8-bit words (32 reads, or 8
    values and 8 stored difference words, or the float table built from them) against the
    float32 gridvolume's precomputed [D, gradient] table, at random points (borders, axes
    of one and two voxels too), the extreme differences +-255 included."""
    if memory < MEMORIES["float table"]:  # the words' own tables, not the float table
        monkeypatch.setattr(grid, "IN_CACHE_TABLE_BYTES", 0)
    values = rng.integers(0, 256, shape).astype(np.uint8)
    values.flat[:3] = (0, 255, 0)  # the 9-bit fields' ends: a difference of 255 and -255
    volume = Volume(values, spacing=(1.0, 2.0, 0.5))
    lanes = np.prod(storage.brick_counts(shape[::-1])) * storage.BRICK**3
    props = {"type": "opacorr", "transfer": "shaded", "lookup_memory": memory * lanes / 2**30}
    packed = mi.load_dict({**props, "volume": volume.plugin_dict()})
    assert (packed._packed is None) == (memory == 0)
    assert packed.grid.float_table == (memory == MEMORIES["float table"])
    assert (packed.grid.corners is None) == (memory != MEMORIES["gradients and faces"])
    table = mi.load_dict({**props, "volume": volume.plugin_dict(compact=False)})
    lo, hi = volume.world_corners().min(0), volume.world_corners().max(0)
    p = mi.Point3f(*(mi.Float(rng.uniform(a - 0.5, b + 0.5, 4000).astype(np.float32))
                     for a, b in zip(lo, hi, strict=True)))
    for got, want in zip(packed.eval_gradient(p), table.eval_gradient(p), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_a_packed_grid_in_cache_is_the_float32_kernel(llvm, rng):
    """Shaded in cache, a packed grid takes the float32 path's [D, gradient] table: the
    march kernel is the float32 gridvolume's own (the same hash), so the two can differ in
    speed only by the machine's noise (bench_user_path_in_cache)."""
    volume = Volume(rng.integers(0, 256, (12, 10, 9)).astype(np.uint8))
    hashes = []
    for compact in (True, False):
        scene = volume_scene(volume, "-z", (16, 16), correction="lacroute", oversampling=3,
                             transfer="shaded")
        scene["integrator"]["volume"] = volume.plugin_dict(compact=compact)
        scene = mi.load_dict(scene)
        scene.integrator()._axis_twins = False  # the grid as stored (not re-stored along z)
        assert scene.integrator().grid.float_table == compact
        hashes.append(march_kernel(scene)["hash"])
    assert hashes[0] == hashes[1]


#: Word gathers a shaded lookup over packed words saves by reading them by rows: the 4 x
#: rows x0 - 1 .. x0 + 2 in 2 words each at 8 bits (not 4), 3 at 16 bits.
ROW_READS_SAVED = {np.uint8: 8, np.uint16: 4}


@pytest.mark.parametrize("dtype", list(ROW_READS_SAVED), ids=["8-bit", "16-bit"])
def test_shaded_lookups_read_the_words_by_rows(llvm, rng, dtype):
    """Without lookup tables (1024^3, 16-bit data) the 32 values of a shaded lookup are read
    by rows: fewer word gathers, and the same gradients bit for bit as 32 reads at random
    points, borders included (against the float32 path's image:
    test_packed_grid_renders_the_float32_image_bit_for_bit)."""
    high = 256 if dtype == np.uint8 else 65536
    volume = Volume(rng.integers(0, high, SHAPE).astype(dtype), spacing=(1.0, 2.0, 0.5))
    scene = mi.load_dict(volume_scene(volume, "30,20", (16, 16), transfer="shaded",
                                      lookup_memory=0.0))
    integrator = scene.integrator()
    assert integrator._packed is None and integrator.grid.corners is None
    lo, hi = volume.world_corners().min(0), volume.world_corners().max(0)
    p = mi.Point3f(*(mi.Float(rng.uniform(a - 0.5, b + 0.5, 4000).astype(np.float32))
                     for a, b in zip(lo, hi, strict=True)))
    gradients, gathers = [], []
    for by_rows in (True, False):
        integrator.grid.row_reads = by_rows
        gradients.append([np.asarray(c) for c in integrator.eval_gradient(p)])
        ir = kernel_ir(march_kernel(scene))
        gathers.append(len(re.findall(r"@llvm\.masked\.gather\.v\d+i32", ir)))
    assert gathers[1] - gathers[0] == ROW_READS_SAVED[dtype]
    for got, want in zip(*gradients, strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("table, low, high, layout", [
    (lookup.FaceWords, -100, 100, storage.Layout(8, -100.0)),  # 8 bits above an offset
    (lookup.CellWords, -100, 100, storage.Layout(8, -100.0)),
    (lookup.FaceWords, -1024, 3072, storage.Layout(16, -1024.0)),  # a CT's, 16 bits
], ids=["face words", "cell words", "16-bit face words"])
def test_corner_tables_hold_the_cells_corner_values(llvm, rng, table, low, high, layout):
    """Each stored voxel's face words (or cell word) give the 8 values of the cell whose
    lower corner it is (clamped at the far faces), offset data included, against numpy."""
    values = rng.integers(low, high, SHAPE).astype(np.int16)
    values.flat[:2] = (low, high - 1)  # the fields' ends
    words = mi.load_dict(Volume(values).plugin_dict()).words
    assert words.layout == layout
    corners = table(words)
    z, y, x = np.indices(values.shape)
    lower = (x, y, z)
    terms = [tuple(words.address(a, mi.UInt32(np.minimum(c + e, n - 1).ravel().astype(np.uint32)))
                   for e in (0, 1))
             for a, (c, n) in enumerate(zip(lower, values.shape[::-1], strict=True))]
    got = corners.corners(words, terms)
    for k, (ex, ey, ez) in enumerate(lookup.CORNERS):
        at = [np.minimum(c + e, n - 1) for c, e, n in zip(lower, (ex, ey, ez),
                                                          values.shape[::-1], strict=True)]
        np.testing.assert_array_equal(np.asarray(got[k]), values[at[2], at[1], at[0]].ravel(),
                                      err_msg=f"{table.__name__} corner {k}")


@pytest.mark.parametrize("order", ["bricks", "linear"])
def test_gradient_words_hold_the_central_differences(llvm, rng, order):
    """Each stored voxel's word decodes to numpy's D[hi] - D[lo] per axis (the table's
    numerator: one-sided at the border), in the storage order of the values."""
    values = rng.integers(0, 256, SHAPE).astype(np.uint8)
    layout = storage.Layout(8)
    words = (mi.load_dict(Volume(values).plugin_dict()).words if order == "bricks" else
             storage.Words(storage.pack(values, layout), layout, values.shape[::-1]))
    assert (words.bricks is not None) == (order == "bricks")
    stored = lookup.gradient_words(words)
    z, y, x = (mi.UInt32(c.ravel().astype(np.uint32)) for c in np.indices(values.shape))
    at = words.address(0, x) + words.address(1, y) + words.address(2, z)
    for axis in range(3):
        want = np.gradient(values.astype(np.float64), axis=2 - axis, edge_order=1)
        span = np.full(values.shape, 2.0)
        first, last = [slice(None)] * 3, [slice(None)] * 3
        first[2 - axis], last[2 - axis] = 0, -1
        span[tuple(first)] = span[tuple(last)] = 1.0
        got = lookup.decode_difference(dr.gather(mi.UInt32, stored, at), axis)
        np.testing.assert_array_equal(np.asarray(got), (want * span).ravel(), err_msg=axis)


def test_scene_file_reads_a_volume_file_in_its_own_type(llvm, rng, tmp_path):
    """An opacorr_grid reading a signed 16-bit NRRD (placed by its header) renders what the
    float32 gridvolume of the same values (placed by to_world) renders."""
    values = rng.integers(-1024, 2000, SHAPE).astype(np.int16)
    spacing = (0.5, 0.5, 1.0)
    nrrd.write(str(tmp_path / "ct.nrrd"), np.ascontiguousarray(values.transpose(2, 1, 0)),
               {"spacings": list(spacing)})
    volume = Volume(values, spacing=spacing)
    write_vol(tmp_path / "ct.vol", values.astype(np.float32))
    text = scene_xml(volume, "ct.nrrd", "-y", (16, 16), correction="lacroute", oversampling=2)
    start = text.index('<texture type="opacorr_grid"')
    end = text.index("</texture>", start) + len("</texture>")
    transform = re.search(r"<transform .*?</transform>", text[start:end]).group(0)
    (tmp_path / "float32.xml").write_text(
        text[:start] + '<volume type="gridvolume" name="volume"><string name="filename" '
        f'value="$volume"/>{transform}</volume>' + text[end:])
    (tmp_path / "packed.xml").write_text(text.replace(transform, ""))  # placed by the header
    want = np.asarray(mi.render(load_scene(tmp_path / "float32.xml", {"volume": "ct.vol"})))
    packed = load_scene(tmp_path / "packed.xml", {})
    packed.integrator()._axis_twins = False  # the grid as stored (not re-stored along y)
    assert packed.integrator().volume.words.layout == storage.Layout(16, float(values.min()))
    assert want.max() > 0.0
    np.testing.assert_array_equal(np.asarray(mi.render(packed)), want)


@pytest.mark.parametrize("body, message", [
    ('<string name="filename" value="missing.nrrd"/>', "missing.nrrd: no such file"),
    ('<string name="filename" value="ct.nrrd"/><float name="colour" value="1"/>',
     "unknown property colour"),
    ('<integer name="bits" value="8"/>', "missing words"),
    ('<string name="filename" value="ct.raw"/><string name="dims" value="2 2"/>',
     "dims must be three numbers"),
])
def test_bad_grid_properties_are_one_line(llvm, tmp_path, body, message):
    (tmp_path / "ct.raw").write_bytes(bytes(8))
    xml = tmp_path / "scene.xml"
    xml.write_text('<scene version="3.0.0"><integrator type="opacorr"><texture '
                   f'type="opacorr_grid" name="volume">{body}</texture></integrator></scene>')
    with pytest.raises(SceneError) as error:
        load_scene(xml, {})
    assert message in str(error.value) and "\n" not in str(error.value)


def test_non_finite_data_is_refused_before_packing(llvm):
    values = np.zeros(SHAPE, np.float32)
    values[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="NaN/Inf values .first at z=1, y=2, x=3"):
        Volume(values).plugin_dict()


@pytest.mark.parametrize("in_cache", [True, False], ids=["float table", "gradient words"])
def test_traversed_parameters_of_a_packed_shaded_grid(llvm, rng, monkeypatch, in_cache):
    """Updating a traversed transfer parameter re-renders a packed shaded grid (its lookup
    tables stay: the words are not traversed) as a scene loaded with that value."""
    if not in_cache:
        monkeypatch.setattr(grid, "IN_CACHE_TABLE_BYTES", 0)
    volume = Volume(rng.integers(0, 256, (12, 11, 10)).astype(np.uint8))

    def scene(ambient):
        return mi.load_dict(volume_scene(volume, "30,20", (16, 16), transfer="shaded",
                                         ambient=ambient))

    updated = scene(0.1)
    params = mi.traverse(updated)
    params["integrator.ambient"] = mi.Float(0.4)
    params.update()
    np.testing.assert_array_equal(np.asarray(mi.render(updated)),
                                  np.asarray(mi.render(scene(0.4))))
