"""What the viewer's page may ask for: the view state and the validation of its messages.

The page sends JSON messages ``{"type": "state", "camera": {...}, "params": {...}}`` (the
whole state each time: the latest one wins), ``{"type": "save", "format": "png"|"exr"}``,
``{"type": "command"}`` or ``{"type": "scene"}``. Only parameters of the table in
:mod:`mi_opacorr.parameters` that :data:`PAGE_PARAMETERS` lists are accepted, each checked by
the table's own check; camera values are finite numbers in their ranges; never a path. A bad
message raises :class:`MessageError` (one line, sent back to the page).
"""

from __future__ import annotations

import dataclasses
import json
import math

from .. import parameters

#: The parameters the page may set (values are checked by the table).
PAGE_PARAMETERS = ("correction", "oversampling", "transfer", "jitter", "opacity_points",
                   "color_points", "transfer_function", "window_low", "window_high",
                   "max_value")

#: Presets the page offers (mi_opacorr.transfer's; ``ramp`` is Eq 7's when nothing is set).
PRESETS = ("window", "bone", "soft_tissue", "ramp")

#: The largest message the server reads (a transfer function of a few hundred points).
MAX_MESSAGE_BYTES = 64 * 1024

#: Camera ranges: elevation short of the poles (the up vector stays defined), zoom and pan.
MAX_ELEVATION = 89.0
ZOOM_RANGE = (0.05, 20.0)
PAN_RANGE = 2.0

MESSAGE_TYPES = ("state", "save", "command", "scene")


class MessageError(ValueError):
    """A message the server refuses (one line, sent back to the page)."""


@dataclasses.dataclass(frozen=True)
class Camera:
    """An orbit camera around the volume's centre: angles in degrees (the CLI's
    ``AZIMUTH,ELEVATION`` view), a zoom factor (> 1: closer) and a pan in units of the
    volume's bounding radius."""

    azimuth: float = 30.0
    elevation: float = 20.0
    zoom: float = 1.0
    pan_x: float = 0.0
    pan_y: float = 0.0

    @property
    def view(self) -> str:
        return f"{self.azimuth:.6g},{self.elevation:.6g}"


@dataclasses.dataclass(frozen=True)
class ViewState:
    camera: Camera = Camera()
    params: tuple = ()  # sorted (name, value) pairs of the page's parameters

    @property
    def options(self) -> dict:
        return dict(self.params)


def _number(where: str, value, low: float, high: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise MessageError(f"{where} must be a finite number, got {value!r}")
    if not low <= value <= high:
        raise MessageError(f"{where} must lie in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def camera_from(message: dict) -> Camera:
    if not isinstance(message, dict):
        raise MessageError(f"camera must be an object, got {message!r}")
    unknown = set(message) - {f.name for f in dataclasses.fields(Camera)}
    if unknown:
        raise MessageError(f"unknown camera field(s): {', '.join(sorted(unknown))}")
    return Camera(
        azimuth=_number("camera.azimuth", message.get("azimuth", 30.0), -1e6, 1e6) % 360.0,
        elevation=_number("camera.elevation", message.get("elevation", 20.0), -MAX_ELEVATION,
                          MAX_ELEVATION),
        zoom=_number("camera.zoom", message.get("zoom", 1.0), *ZOOM_RANGE),
        pan_x=_number("camera.pan_x", message.get("pan_x", 0.0), -PAN_RANGE, PAN_RANGE),
        pan_y=_number("camera.pan_y", message.get("pan_y", 0.0), -PAN_RANGE, PAN_RANGE))


def split_scene_parameters(values: dict) -> tuple[dict, dict]:
    """A scene's ``opacorr`` parameters as ``(initial, fixed)``: those the page edits (its
    first state; a ``transfer_function`` only where it is a preset) and those it does not
    (kept as they are in every frame, the command and the scene XML)."""
    initial, fixed = {}, {}
    for name, value in values.items():
        if name == "dynamic":
            continue  # the viewer's own
        editable = name in PAGE_PARAMETERS and (name != "transfer_function"
                                                or value in PRESETS)
        (initial if editable else fixed)[name] = value
    return initial, fixed


def params_from(message: dict) -> tuple:
    """The page's parameters, checked by the table (the check's one line on error)."""
    if not isinstance(message, dict):
        raise MessageError(f"params must be an object, got {message!r}")
    out = {}
    for name, value in message.items():
        if name not in PAGE_PARAMETERS:
            raise MessageError(f"parameter {name!r} cannot be set from the page; allowed: "
                               f"{', '.join(PAGE_PARAMETERS)}")
        if value is None or value == "":
            continue  # unset: the integrator's default
        if name == "transfer_function" and value not in PRESETS:
            raise MessageError(f"transfer_function must be one of {', '.join(PRESETS)} "
                               f"(no files from the page), got {value!r}")
        try:
            out[name] = parameters.BY_NAME[name].check(name, value)
        except ValueError as e:
            raise MessageError(str(e)) from None
    if out.get("transfer_function") == "ramp":
        del out["transfer_function"]
    return tuple(sorted(out.items()))


def parse(text: str | bytes) -> dict:
    """A message as a dict with a known ``type`` (MessageError otherwise)."""
    if len(text) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message of {len(text)} bytes is larger than {MAX_MESSAGE_BYTES}")
    try:
        message = json.loads(text)
    except (ValueError, UnicodeDecodeError):
        raise MessageError("message is not JSON") from None
    if not isinstance(message, dict) or message.get("type") not in MESSAGE_TYPES:
        raise MessageError(f"message type must be one of {', '.join(MESSAGE_TYPES)}")
    return message


def state_from(message: dict) -> ViewState:
    unknown = set(message) - {"type", "camera", "params", "moving"}
    if unknown:
        raise MessageError(f"unknown state field(s): {', '.join(sorted(unknown))}")
    return ViewState(camera_from(message.get("camera", {})),
                     params_from(message.get("params", {})))
