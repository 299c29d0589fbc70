"""Where a gridvolume sits in the world: its world-to-local matrix and voxel spacing.

Variant-independent (works on any ``mi.Volume``); used by the integrator and by tests.
"""

from __future__ import annotations

import re
import warnings

import numpy as np

#: Relative tolerance when checking the transform parsed from the volume against its bbox
#: (Mitsuba prints matrices with 6 significant digits).
TRANSFORM_CHECK_RTOL = 1e-4

_MATRIX_RE = re.compile(r"to_local\s*=\s*Transform\[\s*matrix=(\[\[.*?\]\])", re.DOTALL)


def volume_to_local(volume) -> np.ndarray:
    """The 4x4 world-to-local matrix of a gridvolume (local = its unit cube), float64.

    Mitsuba 3.9 does not expose ``to_world`` through ``traverse``; its ``to_string`` prints
    the matrix with 6 significant digits. Axis-aligned volumes (the common case: scale and
    translate, possibly mirrored) are rebuilt exactly from the float32 bounding box; others
    use the printed matrix. Either way the result is checked against ``bbox()``.
    """
    bbox = volume.bbox()
    lo = np.array([float(bbox.min[i]) for i in range(3)])
    hi = np.array([float(bbox.max[i]) for i in range(3)])
    match = _MATRIX_RE.search(str(volume))
    if match is None:
        warnings.warn("opacorr: could not read the volume's to_world; assuming it is "
                      "axis-aligned (scale + translate)", stacklevel=3)
        printed = np.eye(4)
    else:
        rows = re.findall(r"\[([^\[\]]+)\]", match.group(1))
        printed = np.array([[float(v) for v in r.split(",")] for r in rows])
    linear = printed[:3, :3]
    if np.count_nonzero(linear - np.diag(np.diag(linear))) == 0:
        extent = hi - lo
        sign = np.sign(np.diag(linear))
        to_local = np.eye(4)
        to_local[:3, :3] = np.diag(sign / extent)
        to_local[:3, 3] = np.where(sign > 0, -lo, hi) / extent
    else:
        to_local = printed
    corners = np.array([[x, y, z, 1.0] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    world = corners @ np.linalg.inv(to_local).T
    scale = max(np.abs(hi - lo).max(), 1e-30)
    if not (np.allclose(world[:, :3].min(0), lo, atol=TRANSFORM_CHECK_RTOL * scale)
            and np.allclose(world[:, :3].max(0), hi, atol=TRANSFORM_CHECK_RTOL * scale)):
        raise ValueError(
            "opacorr: parameter 'volume': its to_world is inconsistent (Mitsuba's to_local does "
            "not invert it, so its bounding box and lookups disagree); a rotate() with a "
            "non-unit axis does this: normalize the axis"
        )
    return to_local


def voxel_spacing(to_local: np.ndarray, resolution) -> tuple[float, float, float]:
    """World-space length of one voxel along each grid axis."""
    to_world = np.linalg.inv(to_local)
    return tuple(float(np.linalg.norm(to_world[:3, i]) / n) for i, n in enumerate(resolution))
