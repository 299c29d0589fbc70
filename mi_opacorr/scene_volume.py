"""A scene file's volume apart from its scene: the file the ``opacorr`` integrator's
``opacorr_grid`` reads (with its read options and placement), the integrator's parameters,
and the scene without the volume (its integrator the one nested in ``opacorr``), parsed by
Mitsuba's own parser (``mi.parser``: defaults substituted, paths and transforms resolved)
without reading the volume's data.

For what renders a scene's volume elsewhere than in the scene's own process: the bricked
render (its slabs read their layers of the file) and ``mi-opacorr view`` (the volume and its
transfer function).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mitsuba as mi
import numpy as np

from .scenefiles import SceneError, as_strings, check_counts, check_declared, one_line
from .storage import GRID_PLUGIN

#: The read options of an ``opacorr_grid`` that ``load_volume`` takes.
READ_OPTIONS = ("format", "dims", "dtype", "byte_order", "spacing")

#: Property types that are parameters' values (not objects, not transforms).
_VALUE_TYPES = ("Bool", "Integer", "Float", "String", "Color")


@dataclass
class SceneVolume:
    """What :func:`split` finds: the volume file, its ``load_volume`` options, its
    ``to_world`` (None: placed by the file), the ``opacorr`` parameters, and the parsed
    scene (Mitsuba's parser state and config) that :meth:`scene_without_volume` makes."""

    path: Path
    options: dict
    to_world: np.ndarray | None
    parameters: dict
    _config: object
    _state: object
    _nodes: tuple[int, int, int | None]  # the opacorr, grid and nested integrator nodes

    def scene_without_volume(self) -> mi.Scene:
        """The scene with ``opacorr`` replaced by its nested integrator (Mitsuba's
        ``path`` where none is nested) and no volume read."""
        integrator, grid, nested = self._nodes
        nodes = self._state.nodes
        nodes[integrator].props = (nodes[nested].props if nested is not None
                                   else mi.Properties("path"))
        nodes[grid].props = mi.Properties("uniform")  # the grid is not read
        try:
            return mi.parser.instantiate(self._config, self._state)
        except (RuntimeError, ValueError) as e:
            raise SceneError(f"{self.path.name}: {one_line(str(e))}") from None


def _values(props: mi.Properties) -> dict:
    out = {}
    for key in props.keys():
        if props.type(key).name in _VALUE_TYPES:
            value = props.get(key)
            out[key] = value if not isinstance(value, mi.ScalarColor3f) else tuple(value)
    return out


def _reference(props: mi.Properties, key: str) -> int | None:
    return props.get(key).index() if key in props.keys() else None


def _opacorr_nodes(scene_path: Path, state) -> tuple[int, int, int | None]:
    """The ``opacorr`` integrator's node, its grid's and its nested integrator's."""
    nodes = state.nodes
    found = [i for i, n in enumerate(nodes) if n.type == mi.ObjectType.Integrator
             and n.props.plugin_name() == "opacorr"]
    if not found:
        raise SceneError(f"{scene_path.name}: the scene has no 'opacorr' integrator")
    props = nodes[found[0]].props
    grid = _reference(props, "volume")
    if grid is None or nodes[grid].props.plugin_name() != GRID_PLUGIN:
        raise SceneError(f"{scene_path.name}: opacorr's volume is not an '{GRID_PLUGIN}' "
                         f"reading a file (a gridvolume is read whole: render without "
                         f"--bricks, or read the file through <texture type=\"{GRID_PLUGIN}\">)")
    nested = [props.get(k).index() for k in props.keys()
              if props.type(k) == mi.Properties.Type.ResolvedReference and k != "volume"
              and nodes[props.get(k).index()].type == mi.ObjectType.Integrator]
    return found[0], grid, nested[0] if nested else None


def split(scene_path: Path, overrides: dict) -> SceneVolume:
    """The volume of the scene file at ``scene_path`` (with ``overrides`` of its declared
    parameters) apart from the scene; one :class:`SceneError` line for a scene without an
    ``opacorr`` reading a volume file."""
    scene_path = Path(scene_path)
    if not scene_path.is_file():
        raise SceneError(f"scene file not found: {scene_path}")
    check_declared(scene_path, overrides)
    check_counts(overrides)
    config = mi.parser.ParserConfig(mi.variant())
    try:
        state = mi.parser.parse_file(config, str(scene_path), **as_strings(overrides))
        mi.parser.transform_all(config, state)
    except (RuntimeError, ValueError) as e:
        raise SceneError(f"{scene_path.name}: {one_line(str(e))}") from None
    nodes = _opacorr_nodes(scene_path, state)
    grid = state.nodes[nodes[1]].props
    if "filename" not in grid.keys():
        raise SceneError(f"{scene_path.name}: opacorr's {GRID_PLUGIN} holds no 'filename'")
    name = Path(grid.get("filename"))
    path = name if name.is_absolute() or name.exists() else scene_path.parent / name
    values = _values(grid)
    options = {k: values[k] for k in READ_OPTIONS if k in values}
    for key in ("dims", "spacing"):  # "256 256 128" as load_volume takes it
        if isinstance(options.get(key), str):
            kind = int if key == "dims" else float
            options[key] = tuple(kind(v) for v in options[key].replace(",", " ").split())
    to_world = (np.array(grid.get("to_world").matrix, np.float64)
                if "to_world" in grid.keys() else None)
    parameters = _values(state.nodes[nodes[0]].props)
    return SceneVolume(path, options, to_world, parameters, config, state, nodes)
