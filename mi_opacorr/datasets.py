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

from .volume_io import VolumeError, read_raw

DATA_ENV = "MI_OPACORR_DATA"

#: Default data folder: ``../shared/data`` relative to the repository root.
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"


class DataError(VolumeError):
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
    """Read a headerless raw volume of ``dims = (x, y, z)``, x fastest, as ``[z, y, x]``
    (:func:`mi_opacorr.volume_io.read_raw`: the size is checked against dims x dtype)."""
    return read_raw(Path(path), dims, dtype, byte_order)


# ------------------------------------------------------------------------- other formats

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
