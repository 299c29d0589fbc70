"""Float64 twin of the transfer functions of :mod:`mi_opacorr.classification`: Eq 7's ramp
and piecewise-linear opacity and colour (``np.interp``: linear between control points,
constant beyond them)."""

from __future__ import annotations

import numpy as np


def piecewise_linear(points, s: np.ndarray) -> np.ndarray:
    """Control points ``[(x, y0, y1, ...), ...]`` at data values ``s``: ``[..., channels]``."""
    rows = np.asarray(points, np.float64)
    s = np.asarray(s, np.float64)
    return np.stack([np.interp(s, rows[:, 0], rows[:, c]) for c in range(1, rows.shape[1])],
                    axis=-1)


def classify(value: np.ndarray, max_value: float, opacity_points=None, color_points=None
             ) -> tuple[np.ndarray, np.ndarray]:
    """``(a, C)`` of data values: the points' opacity and colour where given, else Eq 7's
    ``clip(D / M, 0, 1)`` (colour ``[..., 3]`` when ``color_points`` are given)."""
    ramp = np.clip(np.asarray(value, np.float64) / max_value, 0.0, 1.0)
    a = ramp if opacity_points is None else piecewise_linear(opacity_points, value)[..., 0]
    color = ramp if color_points is None else piecewise_linear(color_points, value)
    return np.clip(a, 0.0, 1.0), color
