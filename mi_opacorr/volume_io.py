"""Your own volume: the field's file formats read into a :class:`Volume` placed in the world.

:func:`load_volume` reads NRRD (pynrrd: raw, gzip, bzip2; attached or detached header),
MetaImage, NIfTI and DICOM series (SimpleITK, the optional ``io`` extra), TIFF stacks
(tifffile), ``.npy``/``.npz``, raw data with a volvis/inviwo ``.dat`` or Voreen ``.vvd`` header
or with explicit ``dims``/``dtype``/``spacing``/``byte_order``, and Mitsuba ``.vol`` grids.

Placement: voxel ``(i, j, k)``'s centre lies at ``origin + direction @ (spacing * (i, j, k))``
in world units; world coordinates are the file's own physical coordinates as stored (NRRD
``space origin``/``space directions``, ITK's origin/spacing/direction), with no LPS/RAS
conversion. Formats without placement (raw, TIFF, ``.npy``) put voxel 0 at the origin with
the identity direction and the given spacing (default 1). Every bad file is one
:class:`VolumeError` line naming the file, the field and the fix.
"""

from __future__ import annotations

import contextvars
import dataclasses
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mitsuba as mi
import nrrd
import numpy as np
import tifffile

from . import storage

#: Formats and the extensions that select them (``format=`` names one explicitly).
EXTENSIONS = {
    ".nrrd": "nrrd", ".nhdr": "nrrd", ".mhd": "metaimage", ".mha": "metaimage",
    ".nii": "nifti", ".nii.gz": "nifti", ".dcm": "dicom", ".tif": "tiff", ".tiff": "tiff",
    ".npy": "numpy", ".npz": "numpy", ".dat": "dat", ".vvd": "vvd", ".raw": "raw",
    ".vol": "vol",
}
FORMATS = tuple(dict.fromkeys(EXTENSIONS.values()))

#: Header type names (NRRD, volvis/inviwo .dat, Voreen) -> numpy dtypes.
TYPE_NAMES = {
    "uchar": "u1", "unsigned char": "u1", "uint8": "u1", "uint8_t": "u1", "char": "i1",
    "signed char": "i1", "int8": "i1", "ushort": "u2", "unsigned short": "u2",
    "uint16": "u2", "uint16_t": "u2", "short": "i2", "int16": "i2", "uint": "u4",
    "uint32": "u4", "int": "i4", "int32": "i4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8", "half": "f2", "float16": "f2",
}

#: Mitsuba .vol encodings this reader takes (version 3): 1 = float32, 3 = uint8.
VOL_ENCODINGS = {1: "<f4", 3: "u1"}
VOL_HEADER_BYTES = 48

BYTE_ORDERS = {"little": "<", "big": ">", None: "<"}

#: Set by load_volume(mapped=True) while it reads.
_MAPPED: contextvars.ContextVar[bool] = contextvars.ContextVar("mapped", default=False)


class VolumeError(ValueError):
    """A volume file that cannot be read as asked: one line, the file, the field, the fix."""


@dataclass
class Volume:
    """A scalar grid placed in the world.

    ``data`` is ``[z, y, x]`` in the stored dtype; ``spacing`` (x, y, z) world units per voxel
    (millimetres where the file says so); ``origin`` the world position of voxel (0, 0, 0)'s
    centre; ``direction`` 3x3, its columns the index axes in the world."""

    data: np.ndarray
    spacing: tuple = (1.0, 1.0, 1.0)
    origin: tuple = (0.0, 0.0, 0.0)
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    path: Path | None = None

    def __post_init__(self) -> None:
        where = str(self.path) if self.path else "volume"
        self.data = np.asanyarray(self.data)  # a np.memmap stays one
        if self.data.ndim != 3 or 0 in self.data.shape:
            raise VolumeError(f"{where}: data must be a non-empty 3D array [z, y, x], got shape "
                              f"{self.data.shape}")
        self.spacing = _vector3(where, "spacing", self.spacing)
        if not all(s > 0.0 for s in self.spacing):
            raise VolumeError(f"{where}: spacing {self.spacing} must be > 0 on every axis "
                              "(pass spacing=(sx, sy, sz))")
        self.origin = _vector3(where, "origin", self.origin)
        self.direction = np.asarray(self.direction, np.float64).reshape(3, 3)
        if not np.all(np.isfinite(self.direction)) or abs(np.linalg.det(self.direction)) < 1e-9:
            raise VolumeError(f"{where}: direction matrix {self.direction.tolist()} is singular "
                              "(its columns must be three independent axis directions)")

    @property
    def dims(self) -> tuple[int, int, int]:
        """(nx, ny, nz)."""
        return tuple(int(n) for n in self.data.shape[::-1])

    def index_to_world(self) -> np.ndarray:
        """4x4: voxel index (i, j, k, 1) -> world position of its centre."""
        m = np.eye(4)
        m[:3, :3] = self.direction @ np.diag(self.spacing)
        m[:3, 3] = self.origin
        return m

    def _local_to_index(self) -> np.ndarray:
        """4x4: a gridvolume's unit cube -> voxel index (voxel centres at (i + 1/2) / n)."""
        m = np.eye(4)
        m[:3, :3] = np.diag(self.dims)
        m[:3, 3] = -0.5
        return m

    def to_world(self) -> np.ndarray:
        """4x4 ``to_world`` of a gridvolume (its unit cube, voxel centres at (i + 1/2) / n)."""
        return self.index_to_world() @ self._local_to_index()

    def placed_by(self, to_world: np.ndarray) -> Volume:
        """This volume placed by a gridvolume's ``to_world`` (its unit cube) instead of its
        header: the inverse of :meth:`to_world` (spacing the index axes' lengths)."""
        index_to_world = np.asarray(to_world, np.float64) @ np.linalg.inv(self._local_to_index())
        axes = index_to_world[:3, :3]
        spacing = np.linalg.norm(axes, axis=0)
        return dataclasses.replace(self, origin=index_to_world[:3, 3], spacing=spacing,
                                   direction=axes / spacing)

    def world_corners(self) -> np.ndarray:
        """The 8 corners of the grid box (outer voxel faces) in world units, ``[8, 3]``."""
        unit = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
        return (unit @ self.to_world().T)[:, :3]

    def plugin_dict(self, compact: bool = True, **overrides) -> dict:
        """The dictionary that nests as ``opacorr``'s ``volume`` in ``mi.load_dict`` (a
        variant must be set), placed by :meth:`to_world`: an ``opacorr_grid`` holding the
        data in its own type (1 byte a voxel for 8-bit data), or with ``compact=False`` a
        float32 ``gridvolume`` (differentiable, readable by any Mitsuba plugin)."""
        if compact:
            return {**storage.plugin_properties(self.data, self.to_world()), **overrides}
        grid = mi.VolumeGrid(np.ascontiguousarray(self.data, np.float32)[..., None])
        return {"type": "gridvolume", "grid": grid,
                "to_world": mi.ScalarTransform4f(self.to_world().tolist()), **overrides}

    def statistics(self) -> dict:
        """Value range, percentiles 1, 50, 99, 99.9 and the fraction of zero voxels."""
        values = self.data.ravel()
        p = np.percentile(values, [1, 50, 99, 99.9])
        return {"min": float(values.min()), "max": float(values.max()),
                "p1": float(p[0]), "p50": float(p[1]), "p99": float(p[2]),
                "p99.9": float(p[3]), "zero_fraction": float(np.mean(values == 0))}


def _vector3(where: str, name: str, value) -> tuple[float, float, float]:
    try:
        out = tuple(float(v) for v in np.ravel(np.asarray(value, np.float64)))
    except (TypeError, ValueError):
        out = ()
    if len(out) != 3 or not all(np.isfinite(out)):
        raise VolumeError(f"{where}: {name} must be 3 finite numbers (x, y, z), got {value!r}")
    return out


# --------------------------------------------------------------------------- entry point


def detect_format(path: Path) -> str:
    """The format named by ``path``'s extension (a folder: a DICOM series or TIFF slices)."""
    if path.is_dir():
        names = [p.suffix.lower() for p in path.iterdir()]
        return "tiff" if names and all(s in (".tif", ".tiff") for s in names) else "dicom"
    name = path.name.lower()
    for ext in sorted(EXTENSIONS, key=len, reverse=True):
        if name.endswith(ext):
            return EXTENSIONS[ext]
    raise VolumeError(f"{path}: unknown volume extension {path.suffix!r}; known: "
                      + ", ".join(EXTENSIONS) + " (or pass format=..., one of "
                      + ", ".join(FORMATS) + ")")


def load_volume(path, *, format: str | None = None, dims=None, dtype=None, spacing=None,
                byte_order: str | None = None, mapped: bool = False) -> Volume:
    """Read a volume file (see the module docstring); ``format`` overrides the extension.
    ``dims`` (x, y, z), ``dtype`` and ``byte_order`` (``little``/``big``) describe raw files;
    ``spacing`` (x, y, z) overrides or supplies the voxel size. ``mapped``: the data of
    uncompressed native-order files (``.vol``, raw, ``.dat``, ``.vvd``) as a read-only
    ``np.memmap``, read only when used (``opacorr_grid`` packs it in slabs: memory stays the
    packed grid); the file must then not change while the volume is in use."""
    token = _MAPPED.set(mapped)
    try:
        return _load_volume(path, format, dims, dtype, spacing, byte_order)
    finally:
        _MAPPED.reset(token)


def _load_volume(path, format, dims, dtype, spacing, byte_order) -> Volume:
    path = Path(path)
    if not path.exists():
        raise VolumeError(f"{path}: no such file or folder")
    kind = format or detect_format(path)
    if kind not in READERS:
        raise VolumeError(f"{path}: unknown format {kind!r}; known: {', '.join(FORMATS)}")
    if byte_order not in BYTE_ORDERS:
        raise VolumeError(f"{path}: byte_order must be 'little' or 'big', got {byte_order!r}")
    raw_options = {"dims": dims, "dtype": dtype, "byte_order": byte_order}
    if kind != "raw" and any(v is not None for v in raw_options.values()):
        given = [k for k, v in raw_options.items() if v is not None]
        raise VolumeError(f"{path}: {', '.join(given)} only apply to raw files; a {kind} "
                          "file describes its own layout")
    volume = READERS[kind](path, **raw_options) if kind == "raw" else READERS[kind](path)
    if spacing is not None:
        volume = Volume(volume.data, spacing, volume.origin, volume.direction, path)
    volume.path = path
    return volume


# --------------------------------------------------------------------------- raw data


def parse_dtype(where: str, name) -> np.dtype:
    """A numpy dtype from a numpy name (``uint16``, ``<u2``) or a header name (``USHORT``)."""
    key = str(name).strip().lower()
    try:
        return np.dtype(TYPE_NAMES.get(key, key))
    except TypeError:
        raise VolumeError(f"{where}: unknown data type {name!r}; e.g. uint8, uint16, int16, "
                          "float32") from None


def read_raw(path: Path, dims, dtype, byte_order: str | None = None, offset: int = 0,
             where: str | None = None) -> np.ndarray:
    """``[z, y, x]`` from a headerless file of x-fastest values, its size checked exactly."""
    where = where or str(path)
    if dims is None or dtype is None:
        raise VolumeError(f"{where}: a raw file needs dims=(nx, ny, nz) and dtype=... "
                          "(or a header: .nrrd, .dat, .vvd)")
    try:
        nx, ny, nz = (int(n) for n in dims)
    except (TypeError, ValueError):
        raise VolumeError(f"{where}: dims must be 3 integers (nx, ny, nz), got {dims!r}") from None
    if min(nx, ny, nz) < 1:
        raise VolumeError(f"{where}: dims must be >= 1, got {(nx, ny, nz)}")
    kind = parse_dtype(where, dtype)
    if kind.itemsize > 1:
        kind = kind.newbyteorder(BYTE_ORDERS[byte_order])
    if not Path(path).is_file():
        raise VolumeError(f"{where}: data file {path} does not exist")
    size = Path(path).stat().st_size - offset
    need = nx * ny * nz * kind.itemsize
    if size != need:
        what = "truncated" if size < need else "larger than its dims"
        raise VolumeError(f"{path}: {what}: it holds {size} bytes of data, dims {(nx, ny, nz)} x "
                          f"{kind.name} ({kind.itemsize} bytes) need {need} bytes; check dims "
                          "and dtype")
    return _array_from_file(path, kind, offset, (nz, ny, nx))


def _array_from_file(path: Path, kind: np.dtype, offset: int, shape: tuple) -> np.ndarray:
    """The file's data from ``offset``: read whole, or (inside :func:`load_volume` with
    ``mapped``) a read-only ``np.memmap`` that the packer reads in slabs."""
    if _MAPPED.get() and kind.isnative:
        return np.memmap(path, kind, "r", offset=offset, shape=shape)
    data = np.fromfile(path, kind, count=int(np.prod(shape)), offset=offset)
    return data.reshape(shape).astype(kind.newbyteorder("="), copy=False)


def _read_raw(path: Path, dims=None, dtype=None, byte_order=None) -> Volume:
    return Volume(read_raw(path, dims, dtype, byte_order), path=path)


# --------------------------------------------------------------------------- headers


def _read_nrrd(path: Path) -> Volume:
    try:
        data, header = nrrd.read(str(path), index_order="C")
    except FileNotFoundError as e:
        raise VolumeError(f"{path}: its data file {e.filename} does not exist") from None
    except (nrrd.NRRDError, ValueError, OSError) as e:
        raise VolumeError(f"{path}: not a readable NRRD file ({e})") from None
    if data.ndim != 3:
        raise VolumeError(f"{path}: NRRD dimension {data.ndim}; a scalar 3D volume is needed")
    return Volume(data, *nrrd_placement(path, header), path)


def nrrd_placement(path: Path, header: dict) -> tuple:
    """``(spacing, origin, direction)`` of an NRRD header (``space directions`` or
    ``spacings``, ``space origin``)."""
    directions = header.get("space directions")
    if directions is not None:
        axes = np.asarray(directions, np.float64)  # one row per index axis (x, y, z)
        if axes.shape != (3, 3) or not np.all(np.isfinite(axes)):
            raise VolumeError(f"{path}: 'space directions' must give 3 vectors of 3 numbers, "
                              f"got {directions!r}")
        spacing = np.linalg.norm(axes, axis=1)
        if not np.all(spacing > 0):
            raise VolumeError(f"{path}: 'space directions' has a zero vector: {axes.tolist()}")
        direction = (axes / spacing[:, None]).T
    else:
        spacing = np.asarray(header.get("spacings", [1.0, 1.0, 1.0]), np.float64)
        direction = np.eye(3)
    origin = np.asarray(header.get("space origin", [0.0, 0.0, 0.0]), np.float64)
    return tuple(spacing), tuple(origin), direction


def _read_itk(path: Path) -> Volume:
    try:  # the optional io extra: imported only when such a file is read
        import SimpleITK as sitk  # noqa: N813  (the name its documentation uses)
    except ImportError:
        raise VolumeError(f"{path}: reading {detect_format(path)} files needs SimpleITK: "
                          "pip install 'mi-opacorr[io]'") from None
    try:
        if path.is_dir():
            files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path))
            if not files:
                raise VolumeError(f"{path}: no DICOM series in this folder")
            image = sitk.ReadImage(files)
        else:
            image = sitk.ReadImage(str(path))
    except RuntimeError as e:
        first = str(e).strip().splitlines()[-1] if str(e).strip() else repr(e)
        raise VolumeError(f"{path}: SimpleITK cannot read it ({first})") from None
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise VolumeError(f"{path}: a scalar 3D image is needed, got dimension "
                          f"{image.GetDimension()} with {image.GetNumberOfComponentsPerPixel()} "
                          "components")
    direction = np.asarray(image.GetDirection(), np.float64).reshape(3, 3)
    return Volume(sitk.GetArrayFromImage(image), image.GetSpacing(), image.GetOrigin(),
                  direction, path)


def _read_tiff(path: Path) -> Volume:
    files = sorted(path.iterdir()) if path.is_dir() else [path]
    try:
        slices = [tifffile.imread(str(f)) for f in files]
    except (OSError, ValueError, tifffile.TiffFileError) as e:
        raise VolumeError(f"{path}: not a readable TIFF stack ({e})") from None
    data = np.stack(slices) if len(slices) > 1 else slices[0]
    if data.ndim != 3:
        raise VolumeError(f"{path}: a TIFF stack of 2D gray slices is needed, got shape "
                          f"{data.shape} (colour or single-slice images are not volumes)")
    return Volume(data, path=path)


def _read_numpy(path: Path) -> Volume:
    try:
        loaded = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise VolumeError(f"{path}: not a readable .npy/.npz file ({e})") from None
    if isinstance(loaded, np.ndarray):
        return Volume(loaded, path=path)
    with loaded:
        keys = list(loaded.keys())
        key = "data" if "data" in keys else (keys[0] if len(keys) == 1 else None)
        if key is None:
            raise VolumeError(f"{path}: an .npz needs one array or one named 'data', has "
                              f"{keys}")
        extra = {k: loaded[k] for k in ("spacing", "origin", "direction") if k in keys}
        return Volume(loaded[key], path=path, **extra)


def _header_fields(path: Path) -> dict[str, str]:
    fields = {}
    for line in path.read_text(errors="replace").splitlines():
        if ":" in line:
            key, value = line.split(":", 1)
            fields[key.strip().lower()] = value.strip()
    return fields


def _numbers(path: Path, key: str, value: str, count: int) -> list[float]:
    try:
        out = [float(v) for v in value.replace(",", " ").split()]
    except ValueError:
        out = []
    if len(out) != count:
        raise VolumeError(f"{path}: field {key!r} must hold {count} numbers, got {value!r}")
    return out


def _read_dat(path: Path) -> Volume:
    """A volvis/QVis or inviwo text ``.dat`` header, or the binary volvis ``.dat`` (three
    little-endian uint16 dims, then uint16 data)."""
    with open(path, "rb") as f:
        head = f.read(4096)
    if b":" not in head or b"\0" in head:
        return _read_binary_dat(path)
    fields = _header_fields(path)
    name = fields.get("objectfilename") or fields.get("rawfile")
    if name is None or "resolution" not in fields:
        raise VolumeError(f"{path}: a .dat header needs ObjectFileName (or RawFile) and "
                          f"Resolution; found fields {sorted(fields)}")
    dims = [int(v) for v in _numbers(path, "Resolution", fields["resolution"], 3)]
    order = "big" if "big" in fields.get("byteorder", "").lower() else "little"
    data = read_raw(path.parent / name, dims, fields.get("format", "uchar"), order,
                    int(fields.get("byteoffset", "0") or 0), where=f"{path} -> {name}")
    key = "slicethickness" if "slicethickness" in fields else "spacing"
    spacing = _numbers(path, key, fields[key], 3) if key in fields else [1.0, 1.0, 1.0]
    origin, direction = [0.0, 0.0, 0.0], np.eye(3)
    if all(f"basisvector{k}" in fields for k in (1, 2, 3)):
        # inviwo: the basis vectors span the whole volume, Offset is its corner
        basis = np.array([_numbers(path, f"BasisVector{k}", fields[f"basisvector{k}"], 3)
                          for k in (1, 2, 3)]).T
        lengths = np.linalg.norm(basis, axis=0)
        spacing = list(lengths / np.array(dims))
        direction = basis / np.where(lengths > 0, lengths, 1.0)
        corner = _numbers(path, "Offset", fields.get("offset", "0 0 0"), 3)
        origin = list(np.asarray(corner) + basis @ (0.5 / np.array(dims)))
    return Volume(data, tuple(spacing), tuple(origin), direction, path)


def _read_binary_dat(path: Path) -> Volume:
    with open(path, "rb") as f:
        raw = f.read(6)
    if len(raw) < 6:
        raise VolumeError(f"{path}: neither a text .dat header nor a binary volvis .dat")
    dims = struct.unpack("<3H", raw)
    return Volume(read_raw(path, dims, "<u2", "little", offset=6), path=path)


def _read_vvd(path: Path) -> Volume:
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise VolumeError(f"{path}: not a valid Voreen .vvd file ({e})") from None
    raw = root.find(".//RawData")
    if raw is None or raw.get("filename") is None:
        raise VolumeError(f"{path}: no <RawData filename=...> element")
    try:
        dims = [int(raw.get(a)) for a in "xyz"]
    except (TypeError, ValueError):
        raise VolumeError(f"{path}: <RawData> needs integer x, y, z attributes") from None
    data = read_raw(path.parent / raw.get("filename"), dims, raw.get("format", "uint8"),
                    where=f"{path} -> {raw.get('filename')}")

    def meta(name: str, default: float) -> list[float]:
        value = root.find(f".//MetaItem[@name='{name}']/value")
        if value is None:
            return [default] * 3
        return _numbers(path, name, " ".join(value.get(a, "") for a in "xyz"), 3)

    spacing = meta("Spacing", 1.0)
    # Voreen's Offset is the volume's corner: voxel 0's centre lies half a voxel inside
    origin = [o + s / 2.0 for o, s in zip(meta("Offset", 0.0), spacing, strict=True)]
    return Volume(data, tuple(spacing), tuple(origin), np.eye(3), path)


def _read_vol(path: Path) -> Volume:
    """Mitsuba's binary ``.vol`` (version 3): float32 or uint8, one channel; placed by the
    bounding box stored in the file."""
    with open(path, "rb") as f:  # the header, then the data straight into one array
        raw = f.read(VOL_HEADER_BYTES)
    size = path.stat().st_size
    if raw[:3] != b"VOL" or len(raw) < VOL_HEADER_BYTES or raw[3] != 3:
        raise VolumeError(f"{path}: not a Mitsuba .vol file (version 3); for other formats use "
                          "mi_opacorr.load_volume with its extension or format=...")
    encoding, nx, ny, nz, channels = struct.unpack_from("<5i", raw, 4)
    if encoding not in VOL_ENCODINGS or channels != 1:
        raise VolumeError(f"{path}: .vol encoding {encoding} with {channels} channels; a "
                          "single-channel float32 (1) or uint8 (3) grid is needed")
    kind = np.dtype(VOL_ENCODINGS[encoding])
    need = nx * ny * nz * kind.itemsize
    if size - VOL_HEADER_BYTES != need:
        raise VolumeError(f"{path}: truncated .vol: {size - VOL_HEADER_BYTES} bytes of "
                          f"data, the header's {nx}x{ny}x{nz} {kind.name} grid needs {need}")
    lo = np.array(struct.unpack_from("<3f", raw, 24), np.float64)
    hi = np.array(struct.unpack_from("<3f", raw, 36), np.float64)
    data = _array_from_file(path, kind, VOL_HEADER_BYTES, (nz, ny, nx))
    extent = hi - lo
    if not np.all(extent > 0):
        lo, extent = np.zeros(3), np.array([nx, ny, nz], np.float64)  # no box: unit voxels
    spacing = extent / np.array([nx, ny, nz])
    return Volume(data, tuple(spacing), tuple(lo + spacing / 2), np.eye(3), path)


READERS = {
    "nrrd": _read_nrrd, "metaimage": _read_itk, "nifti": _read_itk, "dicom": _read_itk,
    "tiff": _read_tiff, "numpy": _read_numpy, "dat": _read_dat, "vvd": _read_vvd,
    "raw": _read_raw, "vol": _read_vol,
}
