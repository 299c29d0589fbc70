"""CT datasets: raw-volume loading, the formats of ``../shared/data`` (raw, NRRD, volvis
``.dat``, SLC, KVS.js scalars, PNG slice stacks) and its classic datasets.

The data are not part of this repository. Their folder is, in order: the ``data_dir``
argument, the ``MI_OPACORR_DATA`` environment variable, or ``../shared/data`` next to the
repository. See ``SOURCES.md`` there for where each file came from and which are lossy.
Arrays are returned as ``[z, y, x]`` (x fastest in the file); spacing is ``(x, y, z)``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import mitsuba as mi
import numpy as np

DATA_ENV = "MI_OPACORR_DATA"

#: Default data folder: ``../shared/data`` relative to the repository root.
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"


class DataError(FileNotFoundError):
    """A dataset or the data folder is missing or does not match its description."""


@dataclass(frozen=True)
class Dataset:
    """A raw volume file: relative path, dims ``(x, y, z)``, type, spacing, provenance."""

    name: str
    path: str
    dims: tuple[int, int, int]
    dtype: str = "uint8"
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    exact: bool = True
    note: str = ""


#: The datasets in ../shared/data that are stored as raw files (bonsai needs zfpy: left out).
DATASETS: dict[str, Dataset] = {
    d.name: d
    for d in [
        Dataset("lobster", "lobster/lobster_301x324x56_uint8_zfplossy.raw", (301, 324, 56),
                spacing=(1.0, 1.0, 1.4), exact=False,
                note="volvis lobster, full size, lossy ZFP preview (precision 8)"),
        Dataset("lobster_small", "lobster/lobster_120x120x34_uint8.raw", (120, 120, 34),
                note="KVS's downsampled volvis lobster; spacing not given (1, 1, 1)"),
        Dataset("engine", "engine/engine_256x256x128_uint8_aligned.raw", (256, 256, 128),
                note="volvis engine; column x = 255 approximate, the rest exact"),
        Dataset("foot", "foot/foot_256x256x256_uint8_zfplossy.raw", (256, 256, 256),
                exact=False, note="volvis foot, lossy ZFP preview (precision 8)"),
        Dataset("hydrogen", "hydrogen/hydrogenatom.raw", (128, 128, 128),
                note="volvis hydrogen atom, exact"),
        Dataset("neghip", "neghip/neghip_66x66x66_uint8.raw", (66, 66, 66),
                note="volvis neghip with its one-voxel zero border, exact"),
        Dataset("nucleon", "nucleon/nucleon.raw", (41, 41, 41), note="volvis nucleon, exact"),
        Dataset("fuel", "fuel/fuel_64x64x64_uint8_zfplossy.raw", (64, 64, 64), exact=False,
                note="volvis fuel, lossy ZFP preview"),
        Dataset("tooth", "tooth/tooth_103x94x161_uint8_zfplossy.raw", (103, 94, 161),
                exact=False, note="volvis tooth, lossy ZFP preview"),
    ]
}


def data_dir(path: str | Path | None = None) -> Path:
    """The data folder (argument, then $MI_OPACORR_DATA, then ../shared/data)."""
    folder = Path(path or os.environ.get(DATA_ENV) or DEFAULT_DATA_DIR)
    if not folder.is_dir():
        raise DataError(
            f"data folder {folder} does not exist: pass --data-dir or set {DATA_ENV} to the "
            "folder holding the CT datasets (see ../shared/data/SOURCES.md)"
        )
    return folder


def load_raw(path: str | Path, dims: tuple[int, int, int], dtype: str = "uint8",
             byte_order: str = "little") -> np.ndarray:
    """Read a headerless raw volume of ``dims = (x, y, z)``, x fastest, as ``[z, y, x]``.

    ``dtype`` is any numpy scalar type name (``uint8``, ``uint16``, ``int16``, ``float32``,
    ...); ``byte_order`` is ``little`` or ``big`` (ignored for 1-byte types).
    """
    if byte_order not in ("little", "big"):
        raise ValueError(f"load_raw: byte_order must be 'little' or 'big', got {byte_order!r}")
    if len(dims) != 3 or any(int(n) < 1 for n in dims):
        raise ValueError(f"load_raw: dims must be three positive sizes (x, y, z), got {dims}")
    path = Path(path)
    if not path.is_file():
        raise DataError(f"volume file not found: {path}")
    kind = np.dtype(dtype).newbyteorder("<" if byte_order == "little" else ">")
    expected = int(np.prod(dims)) * kind.itemsize
    size = path.stat().st_size
    if size != expected:
        raise DataError(
            f"{path}: {size} bytes, but dims {tuple(dims)} of {np.dtype(dtype).name} need "
            f"{expected}: wrong shape or type"
        )
    x, y, z = (int(n) for n in dims)
    return np.fromfile(path, kind).reshape(z, y, x).astype(np.dtype(dtype).newbyteorder("="))


# ------------------------------------------------------------------------- other formats

#: numpy types of the NRRD and inviwo/volvis ``.dat`` type names.
_HEADER_TYPES = {
    "uchar": "uint8", "unsigned char": "uint8", "uint8": "uint8", "char": "int8",
    "int8": "int8", "ushort": "uint16", "unsigned short": "uint16", "uint16": "uint16",
    "short": "int16", "int16": "int16", "float": "float32", "float32": "float32",
    "double": "float64",
}


def load_nrrd(path: str | Path) -> tuple[np.ndarray, tuple[float, float, float]]:
    """A raw-encoded NRRD volume (attached or detached ``datafile``): ``(data, spacing)``."""
    path = Path(path)
    raw = path.read_bytes()
    if not raw.startswith(b"NRRD"):
        raise DataError(f"{path}: not an NRRD file")
    head, _, body = raw.partition(b"\n\n")
    fields = {}
    for line in head.decode("latin-1").splitlines()[1:]:
        if ":" in line and not line.startswith("#"):
            key, value = line.split(":", 1)
            fields[key.strip().lower()] = value.strip().lstrip("=").strip()
    if fields.get("encoding", "raw") != "raw" or fields.get("dimension") != "3":
        raise DataError(f"{path}: only 3D raw-encoded NRRD is supported, got {fields}")
    dtype = _HEADER_TYPES.get(fields.get("type", "").lower())
    if dtype is None:
        raise DataError(f"{path}: unsupported NRRD type {fields.get('type')!r}")
    dims = tuple(int(v) for v in fields["sizes"].split())
    spacing = tuple(float(v) for v in fields.get("spacings", "1 1 1").split())
    order = "big" if fields.get("endian") == "big" else "little"
    if "datafile" in fields or "data file" in fields:
        data_path = path.parent / (fields.get("datafile") or fields["data file"])
        return load_raw(data_path, dims, dtype, order), spacing
    tmp = np.frombuffer(body, np.dtype(dtype).newbyteorder("<" if order == "little" else ">"))
    if tmp.size != int(np.prod(dims)):
        raise DataError(f"{path}: {tmp.size} values, dims {dims} need {int(np.prod(dims))}")
    return tmp.reshape(dims[::-1]).astype(dtype), spacing


def load_dat(path: str | Path) -> np.ndarray:
    """A volvis/inviwo ``.dat`` header (``ObjectFileName``, ``Resolution``, ``Format``) and the
    raw file it names."""
    path = Path(path)
    fields = {}
    for line in path.read_text(errors="replace").splitlines():
        if ":" in line:
            key, value = line.split(":", 1)
            fields[key.strip().lower()] = value.strip()
    try:
        dims = tuple(int(v) for v in fields["resolution"].split())
        dtype = _HEADER_TYPES[fields.get("format", "uchar").lower()]
        return load_raw(path.parent / fields["objectfilename"], dims, dtype)
    except (KeyError, ValueError) as e:
        raise DataError(f"{path}: not a readable .dat header ({e})") from None


def load_slc(path: str | Path) -> tuple[np.ndarray, tuple[float, float, float]]:
    """A VolVis SLC volume (8-bit, raw or RLE-compressed slices, after its RGB icon)."""
    path = Path(path)
    raw = path.read_bytes()
    tokens, pos = [], 0
    while len(tokens) < 12:  # magic, x y z bits, 3 spacings, unit type data_origin compression
        while raw[pos:pos + 1].isspace():
            pos += 1
        end = pos
        while not raw[end:end + 1].isspace():
            end += 1
        tokens.append(raw[pos:end].decode("latin-1"))
        pos = end
    if tokens[0] != "11111" or tokens[4] != "8":
        raise DataError(f"{path}: not an 8-bit SLC file")
    nx, ny, nz = (int(t) for t in tokens[1:4])
    spacing = tuple(float(t) for t in tokens[5:8])
    compression = int(tokens[11])
    # icon: "<w> <h> X" then 3 w h bytes
    icon = raw[pos:raw.index(b"X", pos)].split()
    pos = raw.index(b"X", pos) + 1 + 3 * int(icon[0]) * int(icon[1])
    slices = []
    for _ in range(nz):
        size_end = raw.index(b"X", pos)
        size = int(raw[pos:size_end].split()[0])
        data = raw[size_end + 1:size_end + 1 + size]
        pos = size_end + 1 + size
        if compression == 0:
            slices.append(np.frombuffer(data, np.uint8))
            continue
        out, i = bytearray(), 0
        while i < len(data):
            c = data[i]
            n = c & 0x7F
            if n == 0:
                break
            if c & 0x80:
                out += data[i + 1:i + 1 + n]
                i += 1 + n
            else:
                out += bytes([data[i + 1]]) * n
                i += 2
        slices.append(np.frombuffer(bytes(out), np.uint8))
    volume = np.stack(slices)
    if volume.size != nx * ny * nz:
        raise DataError(f"{path}: decoded {volume.size} voxels, header says {nx * ny * nz}")
    return volume.reshape(nz, ny, nx), spacing


def load_js_scalars(path: str | Path) -> np.ndarray:
    """KVS.js ``LobsterData.js``: ``dimx/dimy/dimz`` and a ``scalars = [...]`` array."""
    text = Path(path).read_text()
    dims = [int(re.search(rf"dim{axis}\s*=\s*(\d+)", text).group(1)) for axis in "xyz"]
    body = text[text.index("scalars = ["):text.index("];")]
    values = np.array(re.findall(r"\d+", body[len("scalars = ["):]), np.uint8)
    if values.size != int(np.prod(dims)):
        raise DataError(f"{path}: {values.size} scalars, dims {dims} need {int(np.prod(dims))}")
    return values.reshape(dims[2], dims[1], dims[0])


def load_png_stack(folder: str | Path, pattern: str = "*.png") -> np.ndarray:
    """A folder of 8-bit grayscale PNG slices, in name order, as ``[z, y, x]`` (read with
    Mitsuba's bitmap loader, so no imaging library is needed; a variant must be set)."""
    files = sorted(Path(folder).glob(pattern))
    if not files:
        raise DataError(f"no {pattern} slices in {folder}")
    slices = []
    for f in files:
        bitmap = mi.Bitmap(str(f))
        slices.append(np.asarray(bitmap).reshape(bitmap.height(), bitmap.width(), -1)[..., 0])
    return np.stack(slices)


def load_dataset(name: str, folder: str | Path | None = None) -> tuple[np.ndarray, Dataset]:
    """Load one of :data:`DATASETS` as ``([z, y, x] array, its Dataset)``."""
    if name not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
    info = DATASETS[name]
    return load_raw(data_dir(folder) / info.path, info.dims, info.dtype), info


def world_extent(dims: tuple[int, int, int], spacing: tuple[float, float, float]) -> np.ndarray:
    """Physical size ``dims * spacing`` scaled so the largest side is 2 (fits [-1, 1]^3)."""
    size = np.asarray(dims, np.float64) * np.asarray(spacing, np.float64)
    return 2.0 * size / size.max()
