"""Your own volume: every reader round-trips files written by the library made for the format,
placement follows the file (spacing, origin, direction), and bad input is one clear line."""

from __future__ import annotations

import gzip

import mitsuba as mi
import nrrd
import numpy as np
import pytest
import tifffile
from helpers import write_dicom_series

from mi_opacorr.volume_io import Volume, VolumeError, load_volume
from mi_opacorr.volumes import write_vol

SPACING = (0.5, 1.25, 2.0)
ORIGIN = (-3.0, 4.0, 0.25)


@pytest.fixture
def data(rng) -> np.ndarray:
    """A small uint16 grid [z, y, x] with distinct values (any axis mix-up shows)."""
    return (rng.random((4, 5, 6)) * 4000).astype(np.uint16)


IDENTITY = np.eye(3)

#: Float32 lookups at voxel centres: the world -> grid map rounds the interpolation weights
#: by ~1e-7, times neighbour differences of up to the data range.
CENTRE_LOOKUP_RTOL = 1e-5


def assert_volume(volume: Volume, data, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0),
                  direction=IDENTITY) -> None:
    np.testing.assert_array_equal(volume.data, data)
    assert volume.data.dtype == data.dtype
    np.testing.assert_allclose(volume.spacing, spacing, rtol=1e-7)
    np.testing.assert_allclose(volume.origin, origin, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(volume.direction, direction, atol=1e-12)


# --------------------------------------------------------------------------- NRRD


@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2"])
@pytest.mark.parametrize("detached", [False, True])
def test_nrrd_space_directions_and_origin(tmp_path, data, encoding, detached):
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns
    header = {"space": "left-posterior-superior", "encoding": encoding,
              "space directions": (rotation @ np.diag(SPACING)).T,  # one row per index axis
              "space origin": np.array(ORIGIN)}
    path = tmp_path / ("v.nhdr" if detached else "v.nrrd")
    nrrd.write(str(path), data, header, index_order="C", detached_header=detached)
    assert_volume(load_volume(path), data, SPACING, ORIGIN, rotation)


def test_nrrd_spacings_big_endian_and_crlf_header(tmp_path, data):
    path = tmp_path / "v.nrrd"
    nrrd.write(str(path), data, {"spacings": list(SPACING), "endian": "big"}, index_order="C")
    assert_volume(load_volume(path), data, SPACING)
    head, _, body = path.read_bytes().partition(b"\n\n")
    crlf = tmp_path / "crlf.nrrd"
    crlf.write_bytes(head.replace(b"\n", b"\r\n") + b"\r\n\r\n" + body)
    assert_volume(load_volume(crlf), data, SPACING)


def test_nrrd_detached_header_without_its_data(tmp_path, data):
    path = tmp_path / "v.nhdr"
    nrrd.write(str(path), data, {}, index_order="C", detached_header=True)
    next(tmp_path.glob("v.raw*")).unlink()
    with pytest.raises(VolumeError, match=r"v.nhdr: its data file .*v\.raw.* does not exist"):
        load_volume(path)


# --------------------------------------------------------------------------- other libraries


def test_tiff_stack_file_and_folder(tmp_path, data):
    tifffile.imwrite(tmp_path / "stack.tif", data, photometric="minisblack")
    assert_volume(load_volume(tmp_path / "stack.tif", spacing=SPACING), data, SPACING)
    folder = tmp_path / "slices"
    folder.mkdir()
    for k, image in enumerate(data):
        tifffile.imwrite(folder / f"slice_{k:03d}.tif", image)
    assert_volume(load_volume(folder), data)


def test_numpy_npy_and_npz(tmp_path, data):
    np.save(tmp_path / "v.npy", data)
    assert_volume(load_volume(tmp_path / "v.npy"), data)
    np.savez(tmp_path / "v.npz", data=data, spacing=SPACING, origin=ORIGIN)
    assert_volume(load_volume(tmp_path / "v.npz"), data, SPACING, ORIGIN)


@pytest.mark.parametrize("name", ["v.mhd", "v.mha", "v.nii.gz"])
def test_simpleitk_formats(tmp_path, data, name):
    sitk = pytest.importorskip("SimpleITK", reason="the io extra (SimpleITK) is not installed")
    image = sitk.GetImageFromArray(data)
    image.SetSpacing(SPACING)
    image.SetOrigin(ORIGIN)
    flip = np.diag([1.0, -1.0, -1.0])
    image.SetDirection(flip.ravel().tolist())
    sitk.WriteImage(image, str(tmp_path / name))
    assert_volume(load_volume(tmp_path / name), data, SPACING, ORIGIN, flip)


def test_dicom_series_folder(tmp_path, data):
    """One file per slice with its position (DICOM tags 0020,0032 etc.), read as a series."""
    pytest.importorskip("SimpleITK", reason="the io extra (SimpleITK) is not installed")
    values = data.astype(np.int16)
    write_dicom_series(tmp_path, values, SPACING, ORIGIN)
    assert_volume(load_volume(tmp_path), values, SPACING, ORIGIN)


# --------------------------------------------------------------------------- raw + headers


@pytest.mark.parametrize("order", ["little", "big"])
def test_raw_with_explicit_layout(tmp_path, data, order):
    path = tmp_path / "v.raw"
    data.astype(">u2" if order == "big" else "<u2").tofile(path)
    got = load_volume(path, dims=(6, 5, 4), dtype="uint16", spacing=SPACING, byte_order=order)
    assert_volume(got, data, SPACING)


def test_inviwo_and_volvis_dat(tmp_path, data):
    data.astype("<u2").tofile(tmp_path / "v.raw")
    (tmp_path / "volvis.dat").write_text(
        "ObjectFileName: v.raw\nResolution: 6 5 4\nSliceThickness: 0.5 1.25 2\n"
        "Format: USHORT\n")
    assert_volume(load_volume(tmp_path / "volvis.dat"), data, SPACING)
    basis = np.diag(np.array(SPACING) * (6, 5, 4))  # inviwo: the whole extent per axis
    (tmp_path / "inviwo.dat").write_text(
        "RawFile: v.raw\nResolution: 6 5 4\nFormat: UINT16\nByteOrder: LittleEndian\n"
        + "".join(f"BasisVector{k + 1}: {' '.join(map(str, basis[:, k]))}\n" for k in range(3))
        + "Offset: -3 4 0.25\n")
    corner = np.array(ORIGIN)
    assert_volume(load_volume(tmp_path / "inviwo.dat"), data, SPACING,
                  corner + 0.5 * np.array(SPACING))
    binary = tmp_path / "binary.dat"
    binary.write_bytes(np.array([6, 5, 4], "<u2").tobytes() + data.astype("<u2").tobytes())
    assert_volume(load_volume(binary), data)


def test_voreen_vvd(tmp_path, data):
    data.astype("<u2").tofile(tmp_path / "v.raw")
    (tmp_path / "v.vvd").write_text(
        '<?xml version="1.0" ?><VoreenData version="1"><Volumes><Volume>'
        '<RawData filename="v.raw" format="uint16" x="6" y="5" z="4" /><MetaData>'
        '<MetaItem name="Offset" type="Vec3MetaData"><value x="-3" y="4" z="0.25" /></MetaItem>'
        '<MetaItem name="Spacing" type="Vec3MetaData"><value x="0.5" y="1.25" z="2" />'
        '</MetaItem></MetaData></Volume></Volumes></VoreenData>')
    assert_volume(load_volume(tmp_path / "v.vvd"), data, SPACING,
                  np.array(ORIGIN) + 0.5 * np.array(SPACING))


def test_mitsuba_vol_placed_by_its_box(tmp_path, data):
    path = write_vol(tmp_path / "v.vol", data.astype(np.float32), bbox_min=(0.0, 0.0, 0.0),
                     bbox_max=(3.0, 6.25, 8.0))
    got = load_volume(path)
    assert_volume(got, data.astype(np.float32), SPACING, 0.5 * np.array(SPACING))


# --------------------------------------------------------------------------- placement


@pytest.mark.parametrize("direction", [np.eye(3), np.diag([-1.0, 1.0, -1.0]),
                                       np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0],
                                                 [0.0, 1.0, 0.0]])])
def test_plugin_dict_puts_voxel_centres_where_the_file_says(llvm, data, direction):
    """Mitsuba's own gridvolume, evaluated at origin + direction @ (spacing * ijk), returns
    voxel ijk's value: the placement is the file's, whatever the axes' order and sign."""
    volume = Volume(data, SPACING, ORIGIN, direction)
    grid = mi.load_dict(volume.plugin_dict(compact=False))
    k, j, i, world = voxel_centres(data, direction)
    got = np.asarray(grid.eval_1(dr_interaction(world)))
    np.testing.assert_allclose(got, data[k, j, i], atol=CENTRE_LOOKUP_RTOL * data.max())


@pytest.mark.parametrize("direction", [np.eye(3), np.diag([-1.0, 1.0, -1.0]),
                                       np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0],
                                                 [0.0, 1.0, 0.0]])])
def test_compact_plugin_dict_reads_voxel_centres_where_the_file_says(llvm, data, direction):
    """The packed opacorr_grid (the default plugin_dict) as the integrator reads it: its
    value at origin + direction @ (spacing * ijk) is voxel ijk's value, exactly."""
    volume = Volume(data, SPACING, ORIGIN, direction)
    integrator = mi.load_dict({"type": "opacorr", "volume": volume.plugin_dict()})
    assert integrator.grid.compact
    k, j, i, world = voxel_centres(data, direction)
    value, _ = integrator.eval_gradient(mi.Point3f(*(mi.Float(np.float32(c)) for c in world)))
    np.testing.assert_allclose(np.asarray(value), data[k, j, i],
                               atol=CENTRE_LOOKUP_RTOL * data.max())


def voxel_centres(data: np.ndarray, direction: np.ndarray) -> tuple:
    """Every voxel's (k, j, i) and its centre's world position (3, n) under the placement."""
    k, j, i = (a.ravel() for a in np.meshgrid(*map(np.arange, data.shape), indexing="ij"))
    world = np.array(ORIGIN)[:, None] + direction @ (np.array(SPACING)[:, None]
                                                     * np.stack([i, j, k]))
    return k, j, i, world


def dr_interaction(points: np.ndarray):
    it = mi.Interaction3f()
    it.p = mi.Point3f(*(mi.Float(np.ascontiguousarray(c, np.float32)) for c in points))
    return it


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(("make", "message"), [
    (lambda d: d / "v.xyz", r"unknown volume extension '\.xyz'"),
    (lambda d: d / "nothing.nrrd", r"nothing\.nrrd: no such file"),
])
def test_unknown_or_missing_files(tmp_path, make, message):
    path = make(tmp_path)
    if path.suffix == ".xyz":
        path.write_bytes(b"1234")
    with pytest.raises(VolumeError, match=message):
        load_volume(path)


def test_raw_size_names_both_byte_counts(tmp_path):
    path = tmp_path / "v.raw"
    np.zeros(100, np.uint8).tofile(path)
    with pytest.raises(VolumeError, match=r"larger than its dims: it holds 100 bytes of data, "
                       r"dims \(4, 4, 4\) x uint8 \(1 bytes\) need 64 bytes"):
        load_volume(path, dims=(4, 4, 4), dtype="uint8")
    with pytest.raises(VolumeError, match=r"needs dims=\(nx, ny, nz\) and dtype"):
        load_volume(path)


def test_header_without_its_data_file(tmp_path):
    (tmp_path / "v.dat").write_text("ObjectFileName: gone.raw\nResolution: 2 2 2\n")
    with pytest.raises(VolumeError, match=r"v\.dat -> gone\.raw: data file .* does not exist"):
        load_volume(tmp_path / "v.dat")


def test_truncated_vol(tmp_path):
    path = write_vol(tmp_path / "v.vol", np.ones((4, 4, 4), np.float32))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(VolumeError, match=r"truncated \.vol: 52 bytes of data, the header's "
                       r"4x4x4 float32 grid needs 256"):
        load_volume(path)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"spacing": (1.0, 0.0, 1.0)}, r"spacing \(1.0, 0.0, 1.0\) must be > 0"),
    ({"spacing": (1.0, -2.0, 1.0)}, r"must be > 0 on every axis"),
    ({"direction": np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])},
     r"direction matrix .* is singular"),
    ({"origin": (0.0, float("nan"), 0.0)}, r"origin must be 3 finite numbers"),
])
def test_bad_placement(data, kwargs, message):
    with pytest.raises(VolumeError, match=message):
        Volume(data, **kwargs)


def test_gzip_raw_is_not_silently_misread(tmp_path, data):
    """A compressed file given as raw has the wrong size: the error says so."""
    path = tmp_path / "v.raw"
    path.write_bytes(gzip.compress(data.astype("<u2").tobytes()))
    with pytest.raises(VolumeError, match=r"need 240 bytes"):
        load_volume(path, dims=(6, 5, 4), dtype="uint16")
