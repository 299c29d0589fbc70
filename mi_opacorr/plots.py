"""Figures for ``scripts/``: labelled image panels shown sRGB-encoded, error maps in their own
units with a colour bar, log axes with readable ticks, goal lines. Needs matplotlib (the
``figures`` extra); only scripts import this module."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter  # noqa: E402

from .outputs import srgb_encode  # noqa: E402

#: Colour map of error images (perceptually uniform, dark = no error).
ERROR_CMAP = "magma"


@dataclass
class Panel:
    """One image of a figure: a render (linear, shown sRGB-encoded) or an error map."""

    image: np.ndarray | None
    title: str = ""
    error: bool = False


def show(ax, panel: Panel, error_max: float | None = None):
    """Draw ``panel`` on ``ax`` without ticks (an image of None leaves the place empty);
    returns the image artist."""
    if panel.image is None:
        ax.axis("off")
        return None
    image = np.asarray(panel.image, np.float64)
    if panel.error:
        gray = np.abs(image if image.ndim == 2 else image[..., :3].mean(-1))
        artist = ax.imshow(gray, cmap=ERROR_CMAP, vmin=0.0,
                           vmax=error_max if error_max else max(gray.max(), 1e-12))
    elif image.ndim == 2 or image.shape[-1] == 1:
        artist = ax.imshow(srgb_encode(image.reshape(image.shape[:2])), cmap="gray",
                           vmin=0.0, vmax=1.0)
    else:
        artist = ax.imshow(srgb_encode(image[..., :3]))
    ax.set_title(panel.title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    return artist


def image_rows(path: Path, rows: list[list[Panel]], title: str = "",
               panel_inches: float = 2.3, error_label: str = "|error|") -> Path:
    """A figure of panel rows; a row of error maps shares one scale and one colour bar."""
    columns = max(len(r) for r in rows)
    fig, axes = plt.subplots(len(rows), columns, squeeze=False,
                             figsize=(panel_inches * columns + 1.0,
                                      panel_inches * len(rows) + 0.6))
    for row, panels in zip(axes, rows, strict=True):
        errors = [p for p in panels if p.error and p.image is not None]
        scale = max((float(np.abs(p.image).max()) for p in errors), default=0.0)
        artist = None
        for ax, panel in zip(row, panels, strict=False):
            drawn = show(ax, panel, scale if panel.error else None)
            artist = drawn if panel.error and drawn is not None else artist
        for ax in row[len(panels):]:
            ax.axis("off")
        if artist is not None:
            fig.colorbar(artist, ax=list(row), fraction=0.02, pad=0.01, label=error_label)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def log_axis(ax, axis: str = "y") -> None:
    """Decade ticks labelled ``1e-3`` style, and 2 and 5 between them (labelled on axes
    shorter than two decades): matplotlib's default labels every minor tick on short ranges,
    which overlap into an unreadable row. Call it after plotting (it reads the limits)."""
    target = ax.yaxis if axis == "y" else ax.xaxis
    label = FuncFormatter(lambda v, _: f"{v:.0e}".replace("e-0", "e-").replace("e+00", "")
                          .replace("e+0", "e"))
    target.set_major_locator(LogLocator(base=10.0, numticks=12))
    target.set_major_formatter(label)
    target.set_minor_locator(LogLocator(base=10.0, subs=(2.0, 5.0), numticks=12))
    low, high = ax.get_ylim() if axis == "y" else ax.get_xlim()
    # under two decades the decades alone leave the axis nearly unlabelled: label 2 and 5 too
    short = low > 0 and high / low < 100.0
    target.set_minor_formatter(label if short else NullFormatter())


def goal_line(ax, value: float, label: str, horizontal: bool = True) -> None:
    """A dashed line at a target, labelled in the legend."""
    line = ax.axhline if horizontal else ax.axvline
    line(value, color="0.3", linestyle="--", linewidth=1.0, label=label)
