"""Transfer functions as the field writes them: piecewise-linear opacity and colour over the
data value, from point lists, ParaView colour-map JSON presets or named presets.

- ``opacity_points``: ``"v0 a0 v1 a1 ..."``, data values ascending in the data's own units,
  opacity per unit step in [0, 1];
- ``color_points``: ``"v0 r0 g0 b0 v1 ..."``, linear RGB in [0, 1];
- a ParaView JSON preset: a list of objects with ``RGBPoints`` (x, r, g, b quadruples) and
  ``Points`` (x, opacity, midpoint, sharpness quadruples). ParaView bends a segment by its
  midpoint and sharpness; here every segment is linear (midpoint 0.5, sharpness 0), and a
  file with other values is read as linear with a logged warning naming the file;
- presets by name, resolved against the volume's histogram (:func:`resolve_preset`).

Functions are constant beyond their end points. numpy only: the Dr.Jit evaluation is in
:mod:`mi_opacorr.classification`, the float64 twin in :mod:`mi_opacorr.twin.transfer`.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Named presets (resolved by :func:`resolve_preset`).
PRESETS = ("ramp", "window", "bone", "soft_tissue")

#: Upper end of the default window: this percentile of the voxels, so that a few bright
#: voxels (metal, noise) do not set the full-intensity value.
WINDOW_HIGH_PERCENTILE = 99.5

#: Histogram bins of Otsu's threshold (the default window's lower end: air / object).
OTSU_BINS = 256

#: Colours of the CT presets (linear RGB).
BONE_COLOR = (0.95, 0.9, 0.8)
TISSUE_COLOR = (0.85, 0.45, 0.35)

#: Peak opacity per unit step of the soft-tissue preset (kept low: tissue is a haze).
TISSUE_OPACITY = 0.08

#: Where bone starts in the preset, as a fraction of the window (low + f (high - low)).
BONE_START = 0.5


class TransferError(ValueError):
    """A transfer function that cannot be used: one line naming the property and the fix."""


@dataclass(frozen=True)
class TransferFunction:
    """Piecewise-linear opacity ``(x, a)`` and colour ``(x, r, g, b)`` control points; either
    may be None (Eq 7 then supplies it: ``a = C = clip(D / M, 0, 1)``)."""

    opacity: tuple[tuple[float, float], ...] | None = None
    color: tuple[tuple[float, float, float, float], ...] | None = None

    @property
    def empty(self) -> bool:
        return self.opacity is None and self.color is None


def parse_points(name: str, text, stride: int) -> tuple[tuple[float, ...], ...] | None:
    """Control points from ``"x y ... x y ..."`` (or a sequence), ``stride`` numbers each:
    ascending ``x``, values in [0, 1]. Empty text gives None."""
    what = "v0 a0 v1 a1 ..." if stride == 2 else "v0 r0 g0 b0 v1 ..."
    if isinstance(text, str):
        if not text.strip():
            return None
        try:
            numbers = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            raise TransferError(f"opacorr: parameter {name!r} must be numbers \"{what}\", got "
                                f"{text!r}") from None
    else:
        numbers = [float(v) for v in np.ravel(text)]
    if not numbers:
        raise TransferError(f"opacorr: parameter {name!r} is an empty list; give \"{what}\"")
    if len(numbers) % stride:
        raise TransferError(f"opacorr: parameter {name!r} has {len(numbers)} numbers, not a "
                            f"multiple of {stride} (\"{what}\")")
    points = np.array(numbers).reshape(-1, stride)
    if not np.all(np.isfinite(points)):
        raise TransferError(f"opacorr: parameter {name!r} holds NaN or Inf: {text!r}")
    if np.any(np.diff(points[:, 0]) <= 0.0):
        raise TransferError(f"opacorr: parameter {name!r}: data values must be ascending, got "
                            f"{points[:, 0].tolist()}")
    values = points[:, 1:]
    if np.any((values < 0.0) | (values > 1.0)):
        kind = "opacities" if stride == 2 else "colours"
        raise TransferError(f"opacorr: parameter {name!r}: {kind} must lie in [0, 1], got "
                            f"{values.ravel().tolist()}")
    return tuple(tuple(float(v) for v in row) for row in points)


def load_paraview(path) -> TransferFunction:
    """The first preset of a ParaView colour-map JSON file."""
    path = Path(path)
    try:
        presets = json.loads(path.read_text())
    except FileNotFoundError:
        raise TransferError(f"opacorr: transfer function file {path} does not exist; give a "
                            "ParaView JSON file or a preset: " + ", ".join(PRESETS)) from None
    except (OSError, json.JSONDecodeError) as e:
        raise TransferError(f"opacorr: transfer function file {path} is not valid JSON ({e})"
                            ) from None
    preset = presets[0] if isinstance(presets, list) and presets else presets
    if not isinstance(preset, dict) or not ({"RGBPoints", "Points"} & set(preset)):
        raise TransferError(f"opacorr: {path}: a ParaView preset needs 'RGBPoints' and/or "
                            "'Points' (a list of such objects)")
    color = parse_points(f"{path.name}: RGBPoints", preset.get("RGBPoints", ""), 4) \
        if "RGBPoints" in preset else None
    opacity = None
    if "Points" in preset:
        quads = parse_points(f"{path.name}: Points", _opacity_quads(path, preset["Points"]), 4)
        if any(abs(q[2] - 0.5) > 1e-9 or abs(q[3]) > 1e-9 for q in quads):
            warnings.warn(f"{path}: midpoint/sharpness other than 0.5/0 are read as linear "
                          "segments", stacklevel=2)
        opacity = tuple((q[0], q[1]) for q in quads)
    return TransferFunction(opacity, color)


def _opacity_quads(path: Path, points) -> list[float]:
    """ParaView's ``Points`` as x, opacity, midpoint, sharpness; the midpoint and sharpness
    of a point are checked for range by :func:`parse_points` only where they are opacities,
    so check them here."""
    numbers = [float(v) for v in points]
    if len(numbers) % 4:
        raise TransferError(f"opacorr: {path.name}: Points has {len(numbers)} numbers, not a "
                            "multiple of 4 (x, opacity, midpoint, sharpness)")
    return numbers


def needs_histogram(transfer_function: str,
                    window: tuple[float | None, float | None]) -> bool:
    """Whether :func:`from_properties` reads the data: a windowed preset without both
    window bounds given (their defaults come from the histogram)."""
    return (transfer_function in PRESETS and transfer_function != "ramp"
            and (window[0] is None or window[1] is None))


def from_properties(opacity_points: str, color_points: str, transfer_function: str,
                    data: np.ndarray, window: tuple[float | None, float | None],
                    counts: np.ndarray | None = None) -> TransferFunction:
    """The transfer function the integrator's properties describe (points override a preset's
    or a file's); ``data`` the grid's values, or its distinct values with their ``counts``."""
    base = TransferFunction()
    if transfer_function:
        if transfer_function in PRESETS:
            base = resolve_preset(transfer_function, data, *window, counts=counts)
        else:
            base = load_paraview(transfer_function)
    opacity = parse_points("opacity_points", opacity_points, 2)
    color = parse_points("color_points", color_points, 4)
    return TransferFunction(opacity if opacity is not None else base.opacity,
                            color if color is not None else base.color)


def otsu_threshold(values: np.ndarray, bins: int = OTSU_BINS,
                   counts: np.ndarray | None = None) -> float:
    """Otsu's threshold of a histogram: the value that best splits it into two classes (in a
    CT scan: air and the object); ``counts`` weighs distinct ``values`` (the same histogram)."""
    values = np.asarray(values).reshape(-1)  # histogrammed in float64 blocks, not copied
    if not values.max() > values.min():
        return float(values.min())  # one value: nothing to split
    # float64 edges whatever the data's type (numpy would take float32 ones for float32 data)
    span = (np.float64(values.min()), np.float64(values.max()))
    counts, edges = np.histogram(values, bins=bins, range=span, weights=counts)
    centres = 0.5 * (edges[:-1] + edges[1:])
    weight = np.cumsum(counts)
    total = weight[-1]
    mean = np.cumsum(counts * centres)
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mean[-1] * weight - mean * total) ** 2 / (weight * (total - weight))
    between = np.nan_to_num(between[:-1], nan=-1.0)
    # classes separated by empty bins give a plateau of equal scores: take its middle
    best = np.flatnonzero(between >= between.max() * (1.0 - 1e-12))
    return float(0.5 * (edges[1 + best[0]] + edges[1 + best[-1]]))


def percentile(data: np.ndarray, q: float, counts: np.ndarray | None = None) -> float:
    """numpy's linear percentile, interpolated in float64 whatever the data's type (so a
    grid gives the same window stored as uint8, int16 or float32), without a float copy;
    ``counts`` weighs distinct sorted ``data`` (then the order statistics are counted)."""
    flat = np.asarray(data).reshape(-1)
    total = flat.size if counts is None else int(np.sum(counts))
    position = q / 100.0 * (total - 1)
    below = int(np.floor(position))
    ranks = [below, min(below + 1, total - 1)]
    if counts is None:
        part = np.partition(flat, ranks)
        low, high = (float(part[r]) for r in ranks)
    else:  # the value of rank r: the first whose cumulative count exceeds r
        low, high = (float(flat[np.searchsorted(np.cumsum(counts), r, side="right")])
                     for r in ranks)
    return low + (position - below) * (high - low)


def window_defaults(data: np.ndarray, counts: np.ndarray | None = None
                    ) -> tuple[float, float]:
    """Default ``window_low`` (Otsu's air/object threshold) and ``window_high`` (the 99.5th
    percentile), ordered and distinct."""
    low = otsu_threshold(data, counts=counts)
    high = percentile(data, WINDOW_HIGH_PERCENTILE, counts)
    if not high > low:
        high = float(np.max(data))
    if not high > low:
        high = low + 1.0
    return low, high


def resolve_preset(name: str, data: np.ndarray, low: float | None = None,
                   high: float | None = None, counts: np.ndarray | None = None
                   ) -> TransferFunction:
    """A named preset in the data's units: ``ramp`` is Eq 7 (no points); ``window`` ramps
    opacity and gray colour from ``low`` to ``high``; ``bone`` ramps opacity 0 -> 1 over the
    upper half of the window in an ivory colour; ``soft_tissue`` is a low opacity hat
    (peak :data:`TISSUE_OPACITY`) over the lower half in a flesh colour, bone above it."""
    if name not in PRESETS:
        raise TransferError(f"opacorr: unknown transfer function preset {name!r}; presets: "
                            + ", ".join(PRESETS) + " (or the path of a ParaView JSON file)")
    if name == "ramp":
        return TransferFunction()
    if low is None or high is None:
        default_low, default_high = window_defaults(data, counts)
        low = default_low if low is None else float(low)
        high = default_high if high is None else float(high)
    if not (math.isfinite(low) and math.isfinite(high) and high > low):
        raise TransferError(f"opacorr: window_low {low!r} must be below window_high {high!r}")
    if name == "window":
        return TransferFunction(((low, 0.0), (high, 1.0)),
                                ((low, 0.0, 0.0, 0.0), (high, 1.0, 1.0, 1.0)))
    bone = low + BONE_START * (high - low)
    if name == "bone":
        return TransferFunction(((bone, 0.0), (high, 1.0)),
                                ((bone, *BONE_COLOR), (high, *BONE_COLOR)))
    middle = 0.5 * (low + bone)
    return TransferFunction(
        ((low, 0.0), (middle, TISSUE_OPACITY), (bone, TISSUE_OPACITY), (high, 1.0)),
        ((low, *TISSUE_COLOR), (bone, *TISSUE_COLOR), (high, *BONE_COLOR)))


def points_text(points) -> str:
    """Control points as the property string (for scene files and ``to_string``)."""
    return " ".join(f"{v:.9g}" for row in points for v in row)


def zero_opacity(tf: TransferFunction, max_value: float, lo: np.ndarray, hi: np.ndarray
                 ) -> np.ndarray:
    """True where every data value in ``[lo, hi]`` has opacity 0: Eq 7 (no opacity points)
    where ``hi <= 0``; piecewise-linear points where the function is 0 at both ends and no
    control point with a positive opacity lies in between (a piecewise-linear function is 0
    on an interval exactly then)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if tf.opacity is None:
        return hi <= 0.0 * max_value
    xs, ys = np.array(tf.opacity).T
    empty = (np.interp(lo, xs, ys) == 0.0) & (np.interp(hi, xs, ys) == 0.0)
    for x, y in zip(xs, ys, strict=True):
        if y > 0.0:
            empty &= ~((lo <= x) & (x <= hi))
    return empty


def table_zero_opacity(table: np.ndarray, low: float, high: float, lo: np.ndarray,
                       hi: np.ndarray) -> np.ndarray:
    """True where every data value in ``[lo, hi]`` reads opacity 0 from ``table``: entries
    over ``[low, high]`` interpolated linearly between neighbours (the ``dynamic`` kernels'
    lookup, :func:`mi_opacorr.classification.lookup`). Conservative: every entry from one
    below ``lo``'s to one above ``hi``'s must be 0 (the kernel's float32 index may land one
    entry off the exact one), so a cell called empty is empty under the table."""
    size = len(table)
    scale = (size - 1) / (high - low)
    first = np.clip(np.floor((np.asarray(lo, np.float64) - low) * scale) - 1, 0, size - 1)
    last = np.clip(np.ceil((np.asarray(hi, np.float64) - low) * scale) + 1, 0, size - 1)
    positive = np.concatenate([[0], np.cumsum(np.asarray(table) > 0.0)])
    return positive[last.astype(np.int64) + 1] == positive[first.astype(np.int64)]


def evaluate(tf: TransferFunction, values: np.ndarray, max_value: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """``(a, RGB)`` of data values in float64, as the integrator classifies them: the
    points where given, Eq 7's ``clip(D / M, 0, 1)`` (gray) otherwise (the pre-integration
    table through a TF is built from this)."""
    values = np.asarray(values, np.float64)
    ramp = np.clip(values / max_value, 0.0, 1.0)
    if tf.opacity is None:
        a = ramp
    else:
        xs, ys = np.array(tf.opacity).T
        a = np.interp(values, xs, ys)
    if tf.color is None:
        rgb = np.repeat(ramp[..., None], 3, axis=-1)
    else:
        rows = np.array(tf.color)
        rgb = np.stack([np.interp(values, rows[:, 0], rows[:, c]) for c in (1, 2, 3)], -1)
    return a, rgb
