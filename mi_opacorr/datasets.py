"""CT datasets: raw-volume loading and the classic datasets of ``../shared/data``.

The data are not part of this repository. Their folder is, in order: the ``data_dir``
argument, the ``MI_OPACORR_DATA`` environment variable, or ``../shared/data`` next to the
repository. See ``SOURCES.md`` there for where each file came from and which are lossy.
Arrays are returned as ``[z, y, x]`` (x fastest in the file); spacing is ``(x, y, z)``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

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
