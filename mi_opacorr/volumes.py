"""Volume data: the Marschner–Lobb test function and Mitsuba ``.vol`` grid files.

Arrays are ``[z, y, x]`` (x fastest in memory), the layout of raw CT files and of Mitsuba's
gridvolume. This module needs numpy only; writing uses Mitsuba's binary ``.vol`` format
(written here directly, so no variant has to be set).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

#: Marschner & Lobb (1994) test-signal parameters used by Lee & Newman (Fig. 7).
ML_FREQUENCY = 6.0  # f_M
ML_ALPHA = 0.25  # alpha

#: Largest value of an 8-bit dataset; the ML grid is scaled to 0..EIGHT_BIT_MAX.
EIGHT_BIT_MAX = 255.0


def marschner_lobb(x, y, z, frequency: float = ML_FREQUENCY, alpha: float = ML_ALPHA):
    r"""The Marschner–Lobb function on [-1, 1]^3, values in [0, 1].

    :math:`\rho = (1 - \sin(\pi z / 2) + \alpha (1 + \rho_r(\sqrt{x^2 + y^2}))) / (2 (1 + \alpha))`
    with :math:`\rho_r(r) = \cos(2 \pi f_M \cos(\pi r / 2))`.
    """
    r = np.sqrt(np.asarray(x) ** 2 + np.asarray(y) ** 2)
    rho_r = np.cos(2.0 * np.pi * frequency * np.cos(np.pi * r / 2.0))
    numerator = 1.0 - np.sin(np.pi * np.asarray(z) / 2.0) + alpha * (1.0 + rho_r)
    return numerator / (2.0 * (1.0 + alpha))


def cell_centres(n: int, lo: float = -1.0, hi: float = 1.0) -> np.ndarray:
    """Centres of ``n`` equal cells on ``[lo, hi]`` (Mitsuba's gridvolume convention)."""
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


def marschner_lobb_grid(n: int = 64, quantize: bool = True) -> np.ndarray:
    """The ML function sampled at the cell centres of an ``n^3`` grid on [-1, 1]^3, scaled to
    0..255 like an 8-bit dataset; rounded to integers when ``quantize`` (float32 ``[z, y, x]``)."""
    c = cell_centres(n)
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    values = marschner_lobb(x, y, z) * EIGHT_BIT_MAX
    if quantize:
        values = np.rint(values)
    return values.astype(np.float32)


def write_vol(path: str | Path, data_zyx: np.ndarray, bbox_min=(0.0, 0.0, 0.0),
              bbox_max=(1.0, 1.0, 1.0), uint8: bool = False) -> Path:
    """Write a single-channel Mitsuba ``.vol`` grid (format version 3): float32 (type 1,
    what Mitsuba's gridvolume reads) or, with ``uint8``, bytes (type 3: 1 byte a voxel, read
    by :func:`mi_opacorr.load_volume` and ``opacorr_grid``).

    The bounding box stored in the file is informational: Mitsuba's gridvolume places the
    grid on the unit cube and uses the scene's ``to_world``.
    """
    data = np.asarray(data_zyx)
    if data.ndim != 3:
        raise ValueError(f"write_vol: data must be a 3D array [z, y, x], got shape {data.shape}")
    if uint8 and data.dtype != np.uint8:
        raise ValueError(f"write_vol: uint8=True needs uint8 data, got {data.dtype}")
    if not uint8 and not np.all(np.isfinite(data)):
        raise ValueError("write_vol: data contains NaN/Inf")
    nz, ny, nx = data.shape
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(b"VOL" + bytes([3]))
        f.write(struct.pack("<iiiii", 3 if uint8 else 1, nx, ny, nz, 1))
        f.write(struct.pack("<6f", *bbox_min, *bbox_max))
        np.ascontiguousarray(data, "u1" if uint8 else "<f4").tofile(f)
    return path


def read_vol(path: str | Path) -> np.ndarray:
    """Read a single-channel float32 Mitsuba ``.vol`` grid as ``[z, y, x]``."""
    raw = Path(path).read_bytes()
    if raw[:3] != b"VOL" or raw[3] != 3:
        raise ValueError(f"read_vol: {path} is not a Mitsuba .vol file (version 3)")
    kind, nx, ny, nz, channels = struct.unpack_from("<iiiii", raw, 4)
    if kind != 1 or channels != 1:
        raise ValueError(f"read_vol: {path}: only single-channel float32 grids are supported")
    data = np.frombuffer(raw, "<f4", offset=48)
    if data.size != nx * ny * nz:
        raise ValueError(f"read_vol: {path} is truncated ({data.size} of {nx * ny * nz} values)")
    return data.reshape(nz, ny, nx).copy()
