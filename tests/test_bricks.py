"""Sort-last rendering on a local Ray cluster: the bricked image against the single-process
``mi.render`` of the same volume, scene and parameters (:mod:`mi_opacorr.bricks`)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import mitsuba as mi
import numpy as np
import pytest
from helpers import empty_cornered_raw, write_dicom_series

from mi_opacorr import bricks, load_volume
from mi_opacorr.bricks import BrickError, Slab, plan_slabs, render_bricked
from mi_opacorr.volume_scenes import volume_scene

ray = pytest.importorskip("ray")

#: Bricked and single-process renders composite the same samples in another order (per slab,
#: then across slabs): float32 rounding, the issue's bound (measured <= 3e-7).
BRICKED_ATOL = 1e-5

DIMS = (20, 18, 44)  # x, y, z: 6 brick layers along z
RESOLUTION = (24, 20)
WORKERS = 2


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A local Ray cluster of 2 workers for the module; the fault marker disarmed."""
    marker = tmp_path_factory.mktemp("fault") / "died"
    marker.touch()
    os.environ[bricks.FAULT_ENV] = str(marker)  # inherited by the workers
    ray.init(num_cpus=WORKERS, include_dashboard=False, log_to_driver=False)
    yield marker
    ray.shutdown()
    del os.environ[bricks.FAULT_ENV]


@pytest.fixture(scope="module")
def volume_file(tmp_path_factory):
    """A random 8-bit raw volume with an empty corner (empty macro cells to skip)."""
    return empty_cornered_raw(tmp_path_factory.mktemp("bricks"), DIMS, 20261217, (16, 8))


OPTIONS = {"dims": DIMS, "dtype": "uint8"}


def single(path, view, fov, spp=1, **parameters) -> np.ndarray:
    scene = mi.load_dict(volume_scene(load_volume(path, **OPTIONS), view, RESOLUTION, fov,
                                      **parameters))
    return np.asarray(mi.render(scene, spp=spp), np.float64)


def check(path, bricks_count, view, fov, spp=1, **parameters) -> np.ndarray:
    want = single(path, view, fov, spp, **parameters)
    got = render_bricked(path, bricks_count, view=view, resolution=RESOLUTION, fov=fov,
                         spp=spp, load_options=OPTIONS, **parameters)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=BRICKED_ATOL)
    assert want[..., 3].max() > 0.5  # the volume is in the picture
    return want


@pytest.mark.parametrize("mode", ["none", "lacroute", "newman", "exact", "geometric",
                                  "preintegrated"])
def test_every_correction_oblique_perspective(llvm, cluster, volume_file, mode):
    check(volume_file, 3, "30,20", 40.0, correction=mode, oversampling=3, max_value=1200.0,
          termination_threshold=1.0)


@pytest.mark.parametrize("view", ["-z", "+z", "+x", "iso"])
def test_views_orthographic_shaded(llvm, cluster, volume_file, view):
    check(volume_file, 2, view, None, transfer="shaded", correction="newman", oversampling=2,
          max_value=1500.0, termination_threshold=1.0)


def test_early_termination_stops_where_the_whole_render_stops(llvm, cluster, volume_file):
    want = check(volume_file, 3, "-z", None, correction="lacroute", oversampling=2,
                 termination_threshold=0.9)
    covered = want[..., 3][want[..., 3] > 0.0]
    assert (covered > 0.9).mean() > 0.5  # most rays through the volume terminate


def test_skipping_jitter_and_a_window_preset(llvm, cluster, volume_file):
    """Empty-space skipping (the empty corner under the window), jittered starts at 4 spp
    and the window taken from the whole grid's histogram, not a slab's."""
    check(volume_file, 3, "20,-30", None, spp=4, correction="newman", oversampling=2,
          jitter=True, transfer_function="window", termination_threshold=1.0)


def test_a_dying_worker_is_retried(llvm, cluster, volume_file):
    cluster.unlink()  # armed: the next slab task exits mid-frame once
    check(volume_file, 2, "-z", None, correction="newman", oversampling=2,
          termination_threshold=1.0)
    assert cluster.exists()  # the fault did happen


def test_slabs_partition_the_grid_on_brick_layers():
    slabs = plan_slabs(44, 3, 8)
    assert [(s.z0, s.z1) for s in slabs] == [(0, 16), (16, 32), (32, 44)]
    assert slabs[1] == Slab(16, 32, 8, 40) and slabs[0].za == 0 and slabs[2].zb == 44
    with pytest.raises(BrickError, match="splits into 1 to 6 slabs"):
        plan_slabs(44, 7, 8)


def test_a_slab_reads_only_its_layers(tmp_path):
    """A worker packs its slab from a 2 GiB file (sparse) in far less memory than the file."""
    path = tmp_path / "big.raw"
    with open(path, "wb") as f:
        f.truncate(1024 * 1024 * 2048)
    code = (
        "import resource, mitsuba as mi; mi.set_variant('llvm_ad_rgb');"
        "from mi_opacorr import bricks, storage;"
        f"source = bricks.Source({str(path)!r}, {{'dims': (1024, 1024, 2048), "
        "'dtype': 'uint8'});"
        "grid = storage.plugin_properties(source.slab(1000, 1016), "
        "source.header().to_world());"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120, check=True)
    assert int(result.stdout.split()[-1]) < 1024  # MiB: the slab is 16 MiB, the file 2 GiB


def write_formats(folder, data: np.ndarray, spacing=(0.9, 1.1, 1.3)) -> dict:
    """The same [z, y, x] uint8 volume in every format a bricked render reads in slabs."""
    import nrrd
    import SimpleITK as sitk  # noqa: N813
    import tifffile
    out = {}
    header = {"spacings": list(spacing)}
    for name, encoding in (("raw.nrrd", "raw"), ("gzip.nrrd", "gzip"), ("bz2.nrrd", "bzip2")):
        path = folder / name
        nrrd.write(str(path), data, {**header, "encoding": encoding}, index_order="C")
        out[name] = path
    detached = folder / "detached.nhdr"
    nrrd.write(str(detached), data, {**header, "encoding": "gzip"}, index_order="C",
               detached_header=True)
    out["detached.nhdr"] = detached
    image = sitk.GetImageFromArray(data)
    image.SetSpacing(spacing)
    image.SetOrigin((1.0, -2.0, 0.5))
    for name, compress in (("zlib.mha", True), ("plain.mhd", False), ("v.nii", False),
                           ("v.nii.gz", True)):
        path = folder / name
        sitk.WriteImage(image, str(path), useCompression=compress)
        out[name] = path
    tifffile.imwrite(str(folder / "pages.tif"), data)
    out["pages.tif"] = folder / "pages.tif"
    stack = folder / "stack"
    stack.mkdir()
    for k, plane in enumerate(data):
        tifffile.imwrite(str(stack / f"z{k:03d}.tif"), plane)
    out["stack"] = stack
    np.save(folder / "v.npy", data)
    out["v.npy"] = folder / "v.npy"
    series = folder / "series"  # a DICOM series: one file a slice
    series.mkdir()
    write_dicom_series(series, data.astype(np.int16), spacing, (3.0, -1.0, 2.0))
    out["series"] = series
    return out


@pytest.fixture(scope="module")
def format_files(tmp_path_factory):
    pytest.importorskip("SimpleITK")
    raw = np.fromfile(empty_cornered_raw(tmp_path_factory.mktemp("fmt"), DIMS, 38, (16, 8)),
                      np.uint8).reshape(DIMS[::-1])
    return write_formats(tmp_path_factory.mktemp("formats"), raw)


@pytest.mark.parametrize("name", ["raw.nrrd", "gzip.nrrd", "bz2.nrrd", "detached.nhdr",
                                  "zlib.mha", "plain.mhd", "v.nii", "v.nii.gz", "pages.tif",
                                  "stack", "v.npy", "series"])
def test_every_format_renders_bricked(llvm, cluster, format_files, name):
    """Each slab read from the file itself (mapped, streamed, by pages, or a DICOM series'
    files of its slices) gives the image of the single-process render of load_volume's
    volume, placement included."""
    path = format_files[name]
    want = np.asarray(mi.render(mi.load_dict(volume_scene(load_volume(path), "30,20",
                                                          RESOLUTION, None))), np.float64)
    got = render_bricked(path, 3, view="30,20", resolution=RESOLUTION)
    assert want[..., 3].max() > 0.5
    np.testing.assert_allclose(got, want, atol=BRICKED_ATOL)


def test_a_streamed_slab_holds_only_its_layers(tmp_path):
    """A gzip NRRD larger than one chunk: a slab's read returns its layers and keeps no more
    than the slab and one chunk of decompressed data (peak RSS of its own process)."""
    code = f"""
import resource, numpy as np, nrrd
from mi_opacorr import slab_files
rng = np.random.default_rng(5)
data = rng.integers(0, 255, (96, 256, 256), dtype=np.uint8)  # 6 MiB a layer block of 16
nrrd.write("{tmp_path}/big.nrrd", data, {{"encoding": "gzip"}}, index_order="C")
del data
slab_files.CHUNK_BYTES = 2**20
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
f = slab_files.open_slabs("{tmp_path}/big.nrrd")
part = f.read(80, 88)
grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
rng = np.random.default_rng(5)
whole = rng.integers(0, 255, (96, 256, 256), dtype=np.uint8)
assert np.array_equal(part, whole[80:88])
print(grown)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    grown_kib = int(result.stdout.strip().splitlines()[-1])
    slab_kib = 8 * 256 * 256 // 1024
    assert grown_kib < 3 * slab_kib + 8 * 1024, grown_kib  # the slab, a chunk, no volume


def test_a_streamed_slab_read_in_parts_equals_its_layers(tmp_path):
    """Parts read in order continue one decompression (its position only moves forward);
    a part before the position restarts it; each part equals the file's layers."""
    import nrrd

    from mi_opacorr import slab_files
    data = np.random.default_rng(9).integers(0, 255, (40, 24, 20), dtype=np.uint8)
    nrrd.write(str(tmp_path / "v.nrrd"), data, {"encoding": "gzip"}, index_order="C")
    f = slab_files.open_slabs(tmp_path / "v.nrrd")
    layers = f.layers(4, 36)
    assert layers.shape == (32, 24, 20) and layers.dtype == np.uint8
    positions = []
    for a in range(0, 32, 8):
        np.testing.assert_array_equal(layers[a:a + 8], data[4 + a:12 + a])
        positions.append(f._cursor.position)
    assert positions == sorted(positions) and len(set(positions)) == 4
    cursor = f._cursor
    np.testing.assert_array_equal(layers[0:3], data[4:7])  # backwards: a new stream
    assert f._cursor is not cursor
    np.testing.assert_array_equal(np.asarray(layers), data[4:36])


@pytest.mark.parametrize("shape", [(40, 24, 16), (37, 21, 19)])  # whole and padded bricks
def test_slab_statistics_from_the_bricks_equal_its_layers(llvm, tmp_path, shape):
    """A slab worker's max and histogram, counted in its packed bricks: those of the layers
    it owns (not its apron), for every slab of a plan."""
    data = np.random.default_rng(11).integers(3, 250, shape, dtype=np.uint8)
    path = tmp_path / "v.raw"
    data.tofile(path)
    source = bricks.Source(str(path), {"dims": shape[::-1], "dtype": "uint8"})
    for slab in plan_slabs(shape[0], 3, 8):
        worker = bricks.SlabRenderer("llvm_ad_rgb", source, slab)
        top, values, counts = worker.statistics(True)
        want_values, want_counts = np.unique(data[slab.z0:slab.z1], return_counts=True)
        assert top == data[slab.z0:slab.z1].max()
        np.testing.assert_array_equal(values, want_values)
        np.testing.assert_array_equal(counts, want_counts)


def test_packing_a_compressed_slab_holds_the_slab_and_a_chunk(tmp_path):
    """A slab worker packing its layers from a gzip NRRD: peak memory (VmHWM, reset before)
    the packed slab and a few decompressed chunks (whatever the slab's size), where reading
    the slab whole took three times the slab."""
    code = f"""
import numpy as np, nrrd
import mi_opacorr
from mi_opacorr import slab_files, storage
mi_opacorr.set_variant("llvm_ad_rgb")
data = np.random.default_rng(5).integers(0, 255, (256, 256, 256), dtype=np.uint8)  # 16 MiB
nrrd.write("{tmp_path}/big.nrrd", data, {{"encoding": "gzip"}}, index_order="C")
del data
slab_files.CHUNK_BYTES = 2**20
def hwm():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))
def rss():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS"))
import drjit as dr, mitsuba as mi
dr.eval(mi.UInt32(np.arange(8, dtype=np.uint32)) + 1)  # the JIT's own start, before measuring
open("/proc/self/clear_refs", "w").write("5")
base = rss()
props = storage.plugin_properties(slab_files.open_slabs("{tmp_path}/big.nrrd").layers(0, 256),
                                  np.eye(4))
print(hwm() - base)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    grown_kib = int(result.stdout.strip().splitlines()[-1])
    slab_kib = 256 * 256 * 256 // 1024
    assert grown_kib < slab_kib + 6 * 1024, grown_kib  # the packed slab, 1 MiB chunks


def test_a_single_dicom_file_is_one_clear_line(tmp_path):
    from mi_opacorr.slab_files import open_slabs
    from mi_opacorr.volume_io import VolumeError
    pytest.importorskip("SimpleITK")
    folder = tmp_path / "series"
    folder.mkdir()
    with pytest.raises(VolumeError, match=r"series: a DICOM series of at least 2 slices is "
                       r"needed, found 0"):
        open_slabs(folder, {"format": "dicom"})


def test_cli_bricks_writes_the_same_exr(llvm, volume_file, tmp_path):
    """``mi-opacorr render VOLUME --bricks 2`` (its own local Ray) writes the EXR of the
    render without ``--bricks``; a bad K is one line."""
    from test_cli import cli, read_exr

    common = [str(volume_file), "--dims", ",".join(map(str, DIMS)), "--dtype", "uint8",
              "--view", "30,20", "--resolution", "16x12", "-D", "correction=newman",
              "-D", "oversampling=2"]
    for name, extra in (("bricked", ["--bricks", "2"]), ("single", [])):
        result = cli("render", *common, *extra, "-o", str(tmp_path / f"{name}.exr"))
        assert result.returncode == 0, result.stderr
    bricked, whole = read_exr(tmp_path / "bricked.exr"), read_exr(tmp_path / "single.exr")
    assert sorted(bricked) == sorted(whole)
    for channel in whole:
        np.testing.assert_allclose(bricked[channel], whole[channel], atol=BRICKED_ATOL)
    result = cli("render", *common, "--bricks", "9", "-o", str(tmp_path / "x.exr"))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        "mi-opacorr: error: --bricks 9: a grid 44 voxels deep splits into 1 to 6 slabs of "
        "whole 8-voxel layers"]


@pytest.mark.parametrize(("address", "message"), [
    ("127.0.0.1:1", r"--ray-address 127\.0\.0\.1:1: nothing answers there"),
    ("no-port-here", r"--ray-address 'no-port-here': expected HOST:PORT"),
])
def test_an_unreachable_cluster_is_one_line_at_once(llvm, volume_file, address, message):
    """An address where no Ray head listens: one line within seconds (Ray itself retries
    for minutes), exit status 2, no Ray log lines."""
    import time

    from test_cli import cli
    start = time.monotonic()
    result = cli("render", str(volume_file), "--dims", ",".join(map(str, DIMS)), "--dtype",
                 "uint8", "--resolution", "8", "--bricks", "2", "--ray-address", address,
                 "-o", "x.exr")
    assert time.monotonic() - start < 30.0
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(message, lines[0]), result.stderr


def test_an_apron_beyond_one_layer(llvm, cluster, volume_file):
    """A unit step of 10 voxels and a gradient step of 9 reach past one 8-voxel layer of the
    slab's neighbour: the apron grows to cover them (a too small one shows in shaded views)."""
    check(volume_file, 3, "30,20", None, transfer="shaded", unit_step=10.0,
          gradient="sample", gradient_step=9.0, correction="lacroute", oversampling=2,
          termination_threshold=1.0)


def surroundings(volume) -> dict:
    """A camera on the volume, an emissive floor behind it and a constant sky (exact
    whatever the sampler), rendered by path."""
    from mi_opacorr.volume_scenes import sensor
    corners = volume.world_corners()
    below = float(corners[:, 2].min()) - 1.0
    return {"type": "scene", "sensor": sensor(volume, "30,20", RESOLUTION),
            "floor": {"type": "rectangle",
                      "to_world": mi.ScalarTransform4f().translate([0.0, 0.0, below]).scale(
                          [8.0 * float(np.ptp(corners[:, 0])), 8.0 * float(np.ptp(corners[:, 1])),
                           1.0]),
                      "emitter": {"type": "area", "radiance": {"type": "rgb",
                                                               "value": [0.2, 0.4, 0.8]}}},
            "integrator": {"type": "path", "max_depth": 2}}


def test_bricks_inside_a_scene_equal_the_single_process_render(llvm, cluster, volume_file):
    """The slabs march in front of each ray's first surface, the scene's radiance behind the
    composite: the single-process opacorr (scene_light = composite) image to 1e-5."""
    volume = load_volume(volume_file, **OPTIONS)
    parameters = {"correction": "newman", "oversampling": 2}
    around = surroundings(volume)
    whole = dict(around)
    whole["integrator"] = {"type": "opacorr", "volume": volume.plugin_dict(),
                           "scene_light": "composite", "nested": around["integrator"],
                           **parameters}
    want = np.asarray(mi.render(mi.load_dict(whole)), np.float64)
    with bricks.BrickedRenderer(volume_file, 3, load_options=OPTIONS,
                                **parameters) as renderer:
        got = renderer.render_in(mi.load_dict(around))
    assert want[..., 3].min() > 0.99  # the floor or the volume everywhere
    assert (want[..., 2] - want[..., 0]).max() > 0.1  # the floor shows through
    np.testing.assert_allclose(got, want, atol=BRICKED_ATOL)


SCENE_XML = """<scene version="3.0.0">
    <default name="scene_light" value="composite"/>
    <integrator type="opacorr">
        <string name="correction" value="newman"/>
        <integer name="oversampling" value="2"/>
        <string name="scene_light" value="$scene_light"/>
        <texture type="opacorr_grid" name="volume">
            <string name="filename" value="{file}"/>
            <string name="dims" value="{dims}"/>
            <string name="dtype" value="uint8"/>
            <transform name="to_world">
                <translate value="-0.6 -0.4 -1.2"/>
                <scale value="1.2 1.0 2.4"/>
            </transform>
        </texture>
        <integrator type="path"><integer name="max_depth" value="2"/></integrator>
    </integrator>
    <shape type="rectangle">
        <transform name="to_world"><translate value="0 0 -1.5"/><scale value="60 60 1"/>
        </transform>
        <emitter type="area"><rgb name="radiance" value="0.2 0.4 0.8"/></emitter>
    </shape>
    <sensor type="perspective">
        <float name="fov" value="45"/>
        <transform name="to_world"><lookat origin="2.5 -3.5 2.5" target="0 0 -0.2"
            up="0 0 1"/></transform>
        <film type="hdrfilm"><integer name="width" value="24"/>
            <integer name="height" value="20"/></film>
        <sampler type="independent"><integer name="sample_count" value="1"/></sampler>
    </sensor>
</scene>
"""


def write_scene_file(folder, volume_file) -> str:
    path = folder / "scene.xml"
    path.write_text(SCENE_XML.format(file=volume_file.name,
                                     dims=" ".join(map(str, DIMS))))  # relative to the scene
    return path


def test_a_scene_files_volume_in_bricks_equals_its_render(llvm, cluster, volume_file):
    """``render_scene_bricked``: the file its opacorr_grid names, placed by the scene's
    to_world (not the file's header), in slabs in front of the floor: the scene's own
    render to 1e-5; a scene whose opacorr traces light paths is one line."""
    from mi_opacorr.scenefiles import load_scene

    path = write_scene_file(volume_file.parent, volume_file)
    want = np.asarray(mi.render(load_scene(path, {})), np.float64)
    got = bricks.render_scene_bricked(path, 3, {})
    assert want[..., 3].min() > 0.99 and (want[..., 2] - want[..., 0]).max() > 0.1
    assert np.abs(want[..., :3] - [0.2, 0.4, 0.8]).max() > 0.2  # the volume is seen
    np.testing.assert_allclose(got, want, atol=BRICKED_ATOL)
    with pytest.raises(BrickError, match=r"^scene.xml: a bricked volume is composited .* "
                       r"scene_light is 'paths': set scene_light = composite"):
        bricks.render_scene_bricked(path, 3, {"scene_light": "paths"})


def test_cli_bricks_of_a_scene_file(llvm, volume_file, tmp_path):
    """``mi-opacorr render scene.xml --bricks 2`` writes the scene's EXR; framing flags are
    refused in one line."""
    from test_cli import cli, read_exr

    from mi_opacorr.scenefiles import load_scene

    path = write_scene_file(volume_file.parent, volume_file)
    result = cli("render", str(path), "--bricks", "2", "-o", str(tmp_path / "bricked.exr"))
    assert result.returncode == 0, result.stderr
    bricked = read_exr(tmp_path / "bricked.exr")
    whole = np.asarray(mi.render(load_scene(path, {})), np.float64)
    for k, channel in enumerate("RGB"):
        np.testing.assert_allclose(bricked[channel], whole[..., k], atol=BRICKED_ATOL)
    result = cli("render", str(path), "--bricks", "2", "--view", "+x")
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "mi-opacorr: error: --view frames a volume file; for a scene file set its "
        "<default>s with -D"]


def test_scene_files_without_a_volume_file_are_one_line(llvm, volume_file, tmp_path):
    """A scene with no opacorr, or whose opacorr reads a gridvolume, cannot be bricked."""
    from mi_opacorr import scene_volume
    from mi_opacorr.scenefiles import SceneError

    plain = tmp_path / "plain.xml"
    plain.write_text('<scene version="3.0.0"><integrator type="path"/></scene>')
    with pytest.raises(SceneError, match=r"^plain.xml: the scene has no 'opacorr' integrator$"):
        scene_volume.split(plain, {})
    grid = tmp_path / "grid.xml"
    grid.write_text('<scene version="3.0.0"><integrator type="opacorr"><volume '
                    'type="gridvolume" name="volume"><string name="filename" value="v.vol"/>'
                    '</volume></integrator></scene>')
    with pytest.raises(SceneError, match=r"^grid.xml: opacorr's volume is not an 'opacorr_grid'"):
        scene_volume.split(grid, {})
    found = scene_volume.split(write_scene_file(volume_file.parent, volume_file), {})
    assert found.path == volume_file.parent / volume_file.name
    assert found.options == {"dims": DIMS, "dtype": "uint8"}
    assert found.parameters == {"correction": "newman", "oversampling": 2,
                                "scene_light": "composite"}


def test_an_address_that_answers_but_is_no_ray_head_gives_up(tmp_path):
    """A port that accepts connections but never speaks Ray: one line once the join times
    out (shortened to 3 s here), in a process of its own (the join thread is left behind)."""
    import socket
    import time

    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        code = ("import mitsuba as mi\nmi.set_variant('llvm_ad_rgb')\n"
                "from mi_opacorr import bricks\nbricks.JOIN_TIMEOUT_S = 3.0\n"
                f"try:\n    bricks._ray('127.0.0.1:{port}')\n"
                "except bricks.BrickError as e:\n    print(e)\n")
        start = time.monotonic()
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                timeout=120)
    assert time.monotonic() - start < 60.0
    assert result.stdout.strip().splitlines() == [
        f"--ray-address 127.0.0.1:{port}: no Ray cluster joined within 3 s (is it a Ray "
        "head's GCS port?)"]
