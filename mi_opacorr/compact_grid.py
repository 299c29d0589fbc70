"""The ``opacorr_grid`` plugin: a scalar grid for ``opacorr`` stored in the data's own type.

Mitsuba's ``gridvolume`` holds every voxel as float32 (and ``opacorr`` used to keep a copy);
this plugin holds the grid as packed words (:mod:`mi_opacorr.storage`: 1 byte a voxel for
8-bit data, 2 for 16-bit, 4 otherwise, lossless) and nothing else. Mitsuba 3 has no
``register_volume``, so it is registered as a texture: nest it in the integrator as

.. code-block:: xml

    <integrator type="opacorr">
        <texture type="opacorr_grid" name="volume">
            <string name="filename" value="engine.nrrd"/>
        </texture>
    </integrator>

``filename`` is any file :func:`mi_opacorr.load_volume` reads (resolved like Mitsuba's own
paths, relative to the scene file), placed where the file says unless ``to_world`` is given
(which then maps the unit cube, as for ``gridvolume``); ``format``, ``dims`` ("x y z"),
``dtype``, ``byte_order`` and ``spacing`` ("x y z") describe raw files. From Python,
``load_volume(path).plugin_dict()`` builds it from memory. The data is not differentiable
(use ``plugin_dict(compact=False)``, a float32 ``gridvolume``, to optimize voxel values).
"""

from __future__ import annotations

from pathlib import Path

import mitsuba as mi
import numpy as np

from . import storage
from .volume_io import VolumeError, load_volume

#: Mitsuba variant this module's plugin class was defined for.
VARIANT = mi.variant()

PLUGIN_NAME = storage.GRID_PLUGIN

#: Properties of a grid read from a file, and of one handed over in memory (bricked words
#: come with their macro-cell ranges).
FILE_KEYS = ("filename", "format", "dims", "dtype", "byte_order", "spacing", "to_world")
MEMORY_KEYS = ("words", "bits", "offset", "nx", "ny", "nz", "bricked", "to_world")
SUMMARY_KEYS = ("range_low", "range_high")
#: A slab of a bricked render (:mod:`mi_opacorr.bricks`): its words are layers
#: ``z_origin .. z_origin + nz`` of a grid ``nz_total`` deep, whose frame it takes.
SLAB_KEYS = ("z_origin", "nz_total")


class OpacorrGrid(mi.Texture):
    """A single-channel grid in packed words, its resolution and its ``to_world``."""

    is_opacorr_grid = True

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        given = props
        keys = set(props.keys())
        allowed = FILE_KEYS if "filename" in keys else MEMORY_KEYS + SUMMARY_KEYS + SLAB_KEYS
        unknown = sorted(keys - set(allowed))
        if unknown:
            raise ValueError(f"opacorr_grid: unknown propert{'ies' if len(unknown) > 1 else 'y'}"
                             f" {', '.join(unknown)}; it takes {', '.join(allowed)}")
        if "filename" in keys:
            name = props.get("filename")
            props = self._load(props, name)  # a dict: read like mi.Properties (in, get)
            self.source = str(name)
        else:
            self.source = "memory"
        self._from_memory(props)
        if "to_world" in keys:  # given: it maps the unit cube, as for gridvolume
            self.to_world = np.array(given.get("to_world").matrix, np.float64)

    @staticmethod
    def _load(props: mi.Properties, name: str) -> dict:
        """The memory properties of the file ``name`` (resolved like Mitsuba's paths)."""
        path = Path(str(mi.file_resolver().resolve(name)))
        options = {key: props.get(key) for key in ("format", "dtype", "byte_order")
                   if key in props}
        for key, kind in (("dims", int), ("spacing", float)):
            if key in props:
                options[key] = tuple(kind(v) for v in _three_numbers(path, key,
                                                                     props.get(key)))
        try:
            volume = load_volume(path, mapped=True, **options)  # packed in slabs
        except VolumeError as error:
            raise ValueError(f"opacorr_grid: {error}") from None
        return volume.plugin_dict()

    def _from_memory(self, props) -> None:
        missing = [k for k in MEMORY_KEYS[:-1] if k not in props]
        if missing:
            raise ValueError(f"opacorr_grid: missing {', '.join(missing)}: give a 'filename', "
                             "or build it with mi_opacorr.load_volume(...).plugin_dict()")
        self.resolution = tuple(int(props.get(k)) for k in ("nx", "ny", "nz"))
        if min(self.resolution) < 1:
            raise ValueError(f"opacorr_grid: resolution {self.resolution} must be >= 1")
        layout = storage.Layout(int(props.get("bits")), float(props.get("offset")))
        bricked = bool(props.get("bricked"))
        ranges = storage.ranges_from(props.get, self.resolution) if bricked else None
        self.words = storage.Words(props.get("words"), layout, self.resolution, bricked,
                                   ranges)
        self.to_world = np.array(props.get("to_world").matrix, np.float64)
        self.z_origin = 0
        if "nz_total" in props:  # a slab: the frame is the whole grid's
            self.z_origin = int(props.get("z_origin"))
            nx, ny, nz = self.resolution
            self.resolution = (nx, ny, int(props.get("nz_total")))
            if not 0 <= self.z_origin <= self.resolution[2] - nz:
                raise ValueError(f"opacorr_grid: a slab of {nz} layers from z_origin "
                                 f"{self.z_origin} does not fit a grid {self.resolution[2]} "
                                 "deep")

    def traverse(self, callback: mi.TraversalCallback) -> None:
        pass  # packed words are not differentiable (plugin_dict(compact=False) is)

    def to_string(self) -> str:
        layout = self.words.layout
        order = "bricks" if self.words.bricks else "linear"
        return (f"OpacorrGrid[resolution = {list(self.resolution)}, bits = {layout.bits}, "
                f"offset = {layout.offset:g}, order = {order}, source = {self.source}]")


def _three_numbers(path: Path, key: str, text) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in str(text).replace(",", " ").split())
    except ValueError:
        out = ()
    if len(out) != 3:
        raise ValueError(f"opacorr_grid: {path}: {key} must be three numbers 'x y z', "
                         f"got {text!r}")
    return out
