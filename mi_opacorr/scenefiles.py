"""Loading scenes with overrides, for the CLI and sweeps alike: a scene file and its
``<default>`` parameters, or the embedded default scene, with every user error as one
:class:`SceneError` line (the file, the parameter, the fix)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import mitsuba as mi

from .parameters import convert
from .scenes import (
    DEFAULT_SCENE_PARAMETERS,
    GENERATED_DIR,
    SCENES_DIR,
    default_scene,
    ensure_generated,
)
from .storage import GRID_PLUGIN
from .volume_io import VolumeError, load_volume


class SceneError(ValueError):
    """A scene that cannot be loaded as asked: reported as one line, no traceback."""


def declared_defaults(path: Path) -> dict[str, str]:
    """The ``<default name="..." value="..."/>`` parameters a scene file declares."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise SceneError(f"{path}: not a valid XML scene ({e})") from None
    except OSError as e:
        raise SceneError(f"cannot read scene file {path}: {e.strerror}") from None
    return {d.get("name"): d.get("value", "") for d in root.iter("default") if d.get("name")}


def reads_through_grid(path: Path) -> bool:
    """Whether the scene file nests an ``opacorr_grid`` (it reads any volume format)."""
    return any(e.get("type") == GRID_PLUGIN for e in ET.parse(path).getroot().iter())


def declared_parameters(path: Path) -> list[str]:
    """Names of the ``<default>`` parameters a scene file declares."""
    return list(declared_defaults(path))


#: Overrides that size the image or its sampling: integers >= 1.
COUNT_KEYS = ("resolution", "width", "height", "spp", "grid")


def check_counts(overrides: dict, prefix: str = "") -> None:
    """Image sizes and sample counts must be integers >= 1 (Mitsuba fails obscurely)."""
    for key in COUNT_KEYS:
        if key in overrides:
            value = str(overrides[key])
            if not value.isdigit() or int(value) < 1:
                raise SceneError(f"{prefix}parameter {key!r} must be an integer >= 1, got "
                                 f"{overrides[key]!r}")


def check_volume_file(path: Path, overrides: dict) -> None:
    """The scene's ``volume`` default names a file that exists (the repository's generated
    volumes are made on first use): a whole Mitsuba ``.vol``, or any volume file where the
    scene reads it through an ``opacorr_grid`` (which reports its own errors, naming it)."""
    defaults = declared_defaults(path)
    if "volume" not in defaults:
        return
    name = str(overrides.get("volume", defaults["volume"]))
    file = Path(name) if Path(name).is_absolute() else path.parent / name
    if not file.exists() and file.parent == GENERATED_DIR and path.parent == SCENES_DIR:
        try:
            ensure_generated(file.stem)
        except VolumeError as e:
            raise SceneError(f"{path.name} reads {name}, which is generated from the data: {e}"
                             ) from None
    if not file.exists():
        raise SceneError(f"{path.name}: volume file {file} does not exist (set -D volume=...)")
    if reads_through_grid(path):
        return  # any format load_volume reads; opacorr_grid's own errors name the file
    if not file.is_file():
        raise SceneError(f"{path.name}: volume file {file} is a folder; read it through "
                         f'<texture type="{GRID_PLUGIN}" name="volume">')
    with open(file, "rb") as f:
        head = f.read(4)
    if head[:3] != b"VOL":
        raise SceneError(f"{path.name}: {file} is not a Mitsuba .vol file; for other formats "
                         "use mi-opacorr render VOLUME, mi-opacorr scene VOLUME -o scene.xml, "
                         "or mi_opacorr.load_volume(...).plugin_dict()")
    try:
        load_volume(file, format="vol")  # checks the size against the header
    except VolumeError as e:
        raise SceneError(f"{path.name}: {e}") from None


def check_declared(path: Path, names, extra: tuple[str, ...] = ()) -> None:
    """Refuse overrides the scene file does not declare (Mitsuba would ignore them)."""
    declared = set(declared_parameters(path)) | set(extra)
    unknown = sorted(set(names) - declared)
    if unknown:
        raise SceneError(f"{path.name} declares no parameter {unknown[0]!r} (overrides need a "
                         f"<default name=...>); declared: {', '.join(sorted(declared)) or 'none'}")


def as_strings(params: dict) -> dict[str, str]:
    """Scene-file parameters as Mitsuba expects them (``load_file`` substitutes strings)."""
    return {k: str(v).lower() if isinstance(v, bool) else str(v) for k, v in params.items()}


def load_scene(path: Path | None, overrides: dict, where: str = ""):
    """The scene file at ``path`` (None: the embedded default scene) with ``overrides``
    for its declared parameters; ``where`` prefixes error messages (e.g. a sweep cell)."""
    prefix = f"{where}: " if where else ""
    if path is None:
        unknown = sorted(set(overrides) - set(DEFAULT_SCENE_PARAMETERS))
        if unknown:
            raise SceneError(f"{prefix}the default scene has no parameter {unknown[0]!r}; "
                             f"parameters: {', '.join(sorted(DEFAULT_SCENE_PARAMETERS))}")
        check_counts(overrides, prefix)
        typed = {k: convert(v) if isinstance(v, str) else v for k, v in overrides.items()}
        loader = lambda: mi.load_dict(default_scene(**typed))  # noqa: E731
    else:
        path = Path(path)
        if not path.is_file():
            raise SceneError(f"{prefix}scene file not found: {path}")
        check_declared(path, overrides)
        check_counts(overrides, prefix)
        check_volume_file(path, overrides)
        loader = lambda: mi.load_file(str(path), **as_strings(overrides))  # noqa: E731
    try:
        return loader()
    except (RuntimeError, ValueError) as e:
        raise SceneError(prefix + (one_line(str(e)) or repr(e))) from None


def one_line(message: str) -> str:
    """One line from a Mitsuba loader error: the plugin's own message where Mitsuba embeds a
    Python traceback (its last line, without the exception class), else all lines joined
    (Mitsuba's own messages continue on indented lines)."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    if "Traceback" in message and lines:
        last = lines[-1]
        return last.split(": ", 1)[1] if last.split(":", 1)[0].endswith("Error") else last
    return " ".join(lines)


def plugin_message(error: BaseException) -> str:
    """The plugin's own message from an exception chain (``mi.render`` wraps errors raised
    inside the integrator), else the outer message on one line."""
    seen = error
    while seen is not None:
        if str(seen).startswith("opacorr:"):
            return str(seen)
        seen = seen.__cause__ or seen.__context__
    return one_line(str(error)) or repr(error)
