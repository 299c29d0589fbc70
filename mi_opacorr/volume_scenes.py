"""Scenes around one :class:`~mi_opacorr.volume_io.Volume`: a camera framed on it in world
units, the scene dictionary ``mi-opacorr render VOLUME`` renders, and the scene file
``mi-opacorr scene VOLUME -o scene.xml`` writes (with ``<default>``s, for sweeps).

Views name the direction the camera looks: ``-z`` looks down the z axis (from +z, image up
+y, like the default scene), ``+x``/``-x``/``+y``/``-y``/``+z`` likewise (image up +z, or +y
when looking along z), ``iso`` looks along (-1, -1, -1), and ``AZIMUTH,ELEVATION`` (degrees)
puts the camera at that azimuth about +z from +x and that elevation above the xy plane.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import mitsuba as mi
import nrrd
import numpy as np

from .parameters import BY_NAME, PARAMETERS, SCENE_KEYS, Derived, convert
from .volume_io import Volume, VolumeError

#: Named views: the direction the camera looks along.
VIEWS = {"+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0), "+y": (0.0, 1.0, 0.0),
         "-y": (0.0, -1.0, 0.0), "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
         "iso": (-1.0, -1.0, -1.0)}

DEFAULT_VIEW = "-z"
DEFAULT_RESOLUTION = (512, 512)

#: Distance of an orthographic camera from the box centre, in bounding-sphere radii (outside).
ORTHOGRAPHIC_DISTANCE = 3.0

#: A perspective camera sits this much farther than where the sphere exactly fills the view.
PERSPECTIVE_MARGIN = 1.05

#: A view closer than this to the z axis (|cos|) takes +y as the image's up, else +z.
NEAR_Z_AXIS = 0.99

#: Direction the key light travels in the camera's frame (right, up, forward): from above and
#: left of the camera, as in the default scene; only the shaded transfer function uses it.
KEY_LIGHT_CAMERA = (-0.6, -0.8, 2.0)


def parse_view(view: str) -> np.ndarray:
    """The unit direction a view looks along (see the module docstring)."""
    if view in VIEWS:
        d = np.array(VIEWS[view])
        return d / np.linalg.norm(d)
    try:
        azimuth, elevation = (math.radians(float(v)) for v in view.split(","))
    except ValueError:
        raise ValueError(f"view {view!r} is not one of {', '.join(VIEWS)} or AZIMUTH,ELEVATION "
                         "in degrees (e.g. 30,20)") from None
    camera = np.array([math.cos(elevation) * math.cos(azimuth),
                       math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    return -camera


def parse_resolution(text: str) -> tuple[int, int]:
    """``W`` or ``WxH`` -> (width, height), both >= 1."""
    try:
        parts = [int(v) for v in str(text).lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or min(parts) < 1:
        raise ValueError(f"resolution {text!r} must be W or WxH with positive integers, "
                         "e.g. 512 or 640x480")
    return parts[0], parts[1]


def camera_frame(volume: Volume, view: str) -> dict:
    """Origin, target, up and the bounding-sphere radius of a camera looking at the volume."""
    corners = volume.world_corners()
    centre = 0.5 * (corners.min(0) + corners.max(0))
    radius = float(np.linalg.norm(corners - centre, axis=1).max())
    look = parse_view(view)
    up = np.array([0.0, 1.0, 0.0]) if abs(look[2]) > NEAR_Z_AXIS else np.array([0.0, 0.0, 1.0])
    return {"target": centre, "look": look, "up": up, "radius": radius}


def sensor(volume: Volume, view: str = DEFAULT_VIEW, resolution=DEFAULT_RESOLUTION,
           fov: float | None = None, spp: int = 1) -> dict:
    """An orthographic (``fov`` None) or perspective camera that frames the whole volume,
    one ray per pixel centre (non-jittered stratified sampler, box filter)."""
    frame = camera_frame(volume, view)
    width, height = resolution
    r = frame["radius"]
    if fov is None:
        origin = frame["target"] - frame["look"] * ORTHOGRAPHIC_DISTANCE * r
        to_world = mi.ScalarTransform4f().look_at(origin=origin.tolist(),
                                                  target=frame["target"].tolist(),
                                                  up=frame["up"].tolist())
        # Mitsuba's orthographic film spans x in [-1, 1] and y in [-h/w, h/w]: scale it so
        # that the bounding sphere fits along both
        scale = r * max(1.0, width / height)
        camera = {"type": "orthographic", "to_world": to_world @ mi.ScalarTransform4f().scale(
            [scale, scale, 1.0])}
    else:
        if not 0.0 < fov < 180.0:
            raise ValueError(f"perspective field of view {fov!r} must lie in (0, 180) degrees")
        distance = PERSPECTIVE_MARGIN * r / math.sin(math.radians(fov) / 2.0)
        origin = frame["target"] - frame["look"] * distance
        camera = {"type": "perspective", "fov": float(fov), "fov_axis": "smaller",
                  "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(),
                                                             target=frame["target"].tolist(),
                                                             up=frame["up"].tolist())}
    camera["sampler"] = {"type": "stratified", "sample_count": spp, "jitter": False}
    camera["film"] = {"type": "hdrfilm", "width": width, "height": height,
                      "rfilter": {"type": "box"}, "pixel_format": "rgb"}
    return camera


def key_light(volume: Volume, view: str) -> dict:
    """The directional key light, fixed to the camera (above and left of it)."""
    frame = camera_frame(volume, view)
    forward = frame["look"]
    right = np.cross(forward, frame["up"])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    a, b, c = KEY_LIGHT_CAMERA
    return {"type": "directional", "direction": (a * right + b * up + c * forward).tolist()}


def integrator_parameters(defines: dict) -> dict:
    """``-D`` strings as typed integrator parameters, each validated by the parameter table
    (so a scene file is never written with a value the integrator refuses)."""
    unknown = sorted(set(defines) - set(SCENE_KEYS))
    if unknown:
        raise ValueError(f"opacorr has no parameter {unknown[0]!r}; parameters: "
                         + ", ".join(SCENE_KEYS))
    typed = {k: convert(v) if isinstance(v, str) else v for k, v in defines.items()}
    for name, value in typed.items():
        check = BY_NAME[name].check
        check(name, value)
    return typed


def volume_scene(volume: Volume, view: str = DEFAULT_VIEW, resolution=DEFAULT_RESOLUTION,
                 fov: float | None = None, grid: dict | None = None, **integrator) -> dict:
    """The ``mi.load_dict`` scene of ``mi-opacorr render VOLUME``: the volume, a camera framed
    on it and a key light (a variant must be set). ``grid``: the integrator's volume, if not
    ``volume.plugin_dict()`` (a slab of a bricked render, framed as the whole)."""
    return {"type": "scene",
            "integrator": {"type": "opacorr",
                           "volume": volume.plugin_dict() if grid is None else grid,
                           **integrator_parameters(integrator)},
            "sensor": sensor(volume, view, resolution, fov),
            "key_light": key_light(volume, view)}


_XML_TYPES = {"string": "string", "integer": "integer", "float": "float", "boolean": "boolean",
              "rgb": "rgb"}


def _xml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple | list | np.ndarray):
        return ", ".join(f"{float(v):.9g}" for v in value)
    if isinstance(value, float):
        return f"{value:.9g}"
    return str(value)


def scene_xml(volume: Volume, volume_file: str, view: str = DEFAULT_VIEW,
              resolution=DEFAULT_RESOLUTION, fov: float | None = None,
              read_options: dict | None = None, **integrator) -> str:
    """A Mitsuba scene file for the volume, every integrator parameter and the camera as
    ``<default>``s (``-D`` / sweep keys). The grid is an ``opacorr_grid`` reading
    ``volume_file`` (relative to the scene, or absolute) in the data's own type, with
    ``read_options`` (``format``, ``dims``, ``dtype``, ``byte_order`` of raw files) as its
    properties."""
    values = {p.name: p.default for p in PARAMETERS}
    values["unit_step"] = min(volume.spacing)
    values["max_value"] = float(volume.data.max()) if volume.data.max() > 0 else 1.0
    values.update(integrator_parameters(integrator))
    # defaults derived from the histogram (the presets' window) stay with the integrator
    values = {k: v for k, v in values.items() if not isinstance(v, Derived)}
    frame = camera_frame(volume, view)
    width, height = resolution
    distance = ORTHOGRAPHIC_DISTANCE * frame["radius"]
    defaults = {**values, "width": width, "height": height, "spp": 1, "volume": volume_file,
                "origin": frame["target"] - frame["look"] * distance,
                "target": frame["target"], "up": frame["up"]}
    lines = ['<scene version="3.0.0">',
             f"    <!-- {volume.dims[0]}x{volume.dims[1]}x{volume.dims[2]} voxels, spacing "
             f"{_xml_value(volume.spacing)}, from {xml_comment(str(volume.path))}; view "
             f"{xml_comment(view)}. Written by mi-opacorr scene; every <default> can be set "
             "with mi-opacorr render SCENE -D name=value or swept. -->"]
    lines += [f"    <default name={quoteattr(k)} value={quoteattr(_xml_value(v))}/>"
              for k, v in defaults.items()]
    lines += ['', '    <integrator type="opacorr" id="integrator">']
    lines += [f'        <{_XML_TYPES[p.kind]} name="{p.name}" value="${p.name}"/>'
              for p in PARAMETERS if p.name in values]
    matrix = " ".join(f"{v:.12g}" for v in volume.to_world().ravel())
    lines += ['        <texture type="opacorr_grid" name="volume">',
              '            <string name="filename" value="$volume"/>']
    lines += [f'            <string name="{k}" value={quoteattr(_xml_option(v))}/>'
              for k, v in (read_options or {}).items() if v is not None]
    lines += [f'            <transform name="to_world"><matrix value="{matrix}"/></transform>',
              '        </texture>', '    </integrator>', '']
    light = key_light(volume, view)["direction"]
    lines += ['    <emitter type="directional">',
              f'        <vector name="direction" value="{_xml_value(light)}"/>',
              '    </emitter>', '']
    lines += _sensor_xml(frame, width, height, fov)
    return "\n".join(lines + ["</scene>", ""])


def _xml_option(value) -> str:
    """A read option as opacorr_grid's string property (dims "x y z")."""
    if isinstance(value, tuple | list):
        return " ".join(str(v) for v in value)
    return str(value)


def _sensor_xml(frame: dict, width: int, height: int, fov: float | None) -> list[str]:
    r = frame["radius"]
    if fov is None:
        scale = r * max(1.0, width / height)
        head = ['    <sensor type="orthographic">', '        <transform name="to_world">',
                f'            <scale x="{scale:.9g}" y="{scale:.9g}"/>']
    else:
        head = ['    <sensor type="perspective">', f'        <float name="fov" value="{fov:g}"/>',
                '        <string name="fov_axis" value="smaller"/>',
                '        <transform name="to_world">']
    return head + [
        '            <lookat origin="$origin" target="$target" up="$up"/>',
        '        </transform>',
        '        <sampler type="stratified">',
        '            <integer name="sample_count" value="$spp"/>',
        '            <boolean name="jitter" value="false"/>',
        '        </sampler>',
        '        <film type="hdrfilm">',
        '            <integer name="width" value="$width"/>',
        '            <integer name="height" value="$height"/>',
        '            <string name="pixel_format" value="rgb"/>',
        '            <rfilter type="box"/>',
        '        </film>',
        '    </sensor>']


def xml_comment(text: str) -> str:
    """Text safe inside an XML comment."""
    return text.replace("--", "- -")


def write_scene(volume: Volume, path: Path, view: str = DEFAULT_VIEW,
                resolution=DEFAULT_RESOLUTION, fov: float | None = None,
                read_options: dict | None = None, **integrator) -> tuple[Path, Path]:
    """Write the scene file ``path`` that reads the volume's own file (``volume.path``, with
    the ``read_options`` it was read with) through an ``opacorr_grid``: nothing is copied.
    A volume built in memory (no file) is first written beside the scene as
    ``<stem>.nrrd`` in its own type (lossless). Each file is written atomically: on any
    error none is left half-written. Returns ``(scene, volume file)``."""
    path = Path(path)
    if not path.parent.is_dir():
        raise VolumeError(f"cannot write {path}: directory {path.parent} does not exist")
    source = Path(volume.path) if volume.path is not None else None
    written = source is None or not source.exists()
    if written:
        source, read_options = path.with_suffix(".nrrd"), None
    text = scene_xml(volume, scene_relative(source, path.parent), view, resolution, fov,
                     read_options, **integrator)
    temporary = [path.with_name(f".{path.name}.tmp{os.getpid()}")]
    if written:
        temporary.append(source.with_name(f".{source.name}.tmp{os.getpid()}"))
    try:
        temporary[0].write_text(text)
        if written:
            write_nrrd(temporary[1], volume)
            temporary[1].replace(source)
        temporary[0].replace(path)
    finally:
        for tmp in temporary:
            tmp.unlink(missing_ok=True)
    return path, source


def scene_relative(file: Path, scene_dir: Path) -> str:
    """``file`` as a scene file in ``scene_dir`` names it: relative where it lies below that
    folder (the scene and its data move together), else absolute."""
    file, scene_dir = Path(file).resolve(), Path(scene_dir).resolve()
    return str(file.relative_to(scene_dir) if file.is_relative_to(scene_dir) else file)


def write_nrrd(path: Path, volume: Volume) -> None:
    """The volume's data in its own type as an attached-header NRRD (x fastest), with its
    spacing; placement is in the scene's ``to_world``."""
    nrrd.write(str(path), np.asarray(volume.data).transpose(2, 1, 0),
               {"spacings": [float(v) for v in volume.spacing], "encoding": "raw"})
