"""The viewer's renders: one volume loaded once, its scenes, the camera and the transfer
function as kernel inputs.

:class:`Renderer` is used from one thread only (the server's render thread owns every
Mitsuba and Dr.Jit call). Per combination of the parameters that change the traced code
(correction, oversampling, transfer, jitter) it keeps two scenes over the same grid: the
full frame and a coarse one (a quarter of the resolution, N = 1) for frames while the mouse
moves. The camera and the key light move through ``mi.traverse`` (their transforms are
kernel inputs) and the transfer function, the window and ``max_value`` through the
integrator's :meth:`~mi_opacorr.integrator.OpacorrIntegrator.set_transfer` (its values are
kernel inputs in the integrator's ``dynamic`` mode): a drag compiles nothing new.
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi
import numpy as np

from .. import volume_scenes
from ..volume_io import Volume
from .state import Camera, ViewState

#: The coarse frame's share of the resolution, per axis, and its oversampling.
COARSE_DIVISOR = 4
COARSE_OVERSAMPLING = 1

#: The parameters whose change traces another kernel (a new pair of scenes, cached).
TRACED = ("correction", "oversampling", "transfer", "jitter")

#: The parameters of the transfer function (kernel inputs: set on the integrator when they
#: change; rebuilding its tables and empty cells costs tens of ms at 256^3).
TRANSFER = ("opacity_points", "color_points", "transfer_function", "window_low",
            "window_high", "max_value")


def camera_to_world(volume: Volume, camera: Camera, resolution: tuple[int, int]):
    """The orthographic camera of ``camera`` framing the volume (the CLI's framing at zoom 1,
    panned in the image plane by ``pan`` bounding radii)."""
    frame = volume_scenes.camera_frame(volume, camera.view)
    r, look, up = frame["radius"], frame["look"], frame["up"]
    right = np.cross(look, up)
    target = frame["target"] + r * (camera.pan_x * right + camera.pan_y * up)
    origin = target - look * volume_scenes.ORTHOGRAPHIC_DISTANCE * r
    width, height = resolution
    scale = r * max(1.0, width / height) / camera.zoom
    return mi.ScalarTransform4f().look_at(origin=origin.tolist(), target=target.tolist(),
                                          up=up.tolist()) @ mi.ScalarTransform4f().scale(
        [scale, scale, 1.0])


def light_to_world(volume: Volume, camera: Camera):
    """The key light follows the camera (the CLI's key light for this view)."""
    d = np.asarray(volume_scenes.key_light(volume, camera.view)["direction"], np.float64)
    d /= np.linalg.norm(d)
    up = [0.0, 0.0, 1.0] if abs(d[2]) < 0.9 else [0.0, 1.0, 0.0]
    # a directional emitter's light travels along its frame's +z
    return mi.ScalarTransform4f().look_at(origin=[0.0, 0.0, 0.0], target=d.tolist(), up=up)


class Renderer:
    """Frames of one volume for a stream of view states."""

    def __init__(self, volume: Volume, resolution: tuple[int, int] = (512, 512),
                 fixed: dict | None = None) -> None:
        self.volume = volume
        self.resolution = resolution
        self.fixed = dict(fixed or {})  # parameters the page does not edit (a scene's)
        self._scenes: dict[tuple, dict] = {}
        self._traversed: dict[int, mi.SceneParameters] = {}  # per scene, made once
        self._transfer: dict[int, dict] = {}  # per scene, its transfer function's values
        self._grid = volume.plugin_dict()

    def _scenes_for(self, state: ViewState) -> dict:
        options = state.options
        key = tuple(options.get(name) for name in TRACED)
        if key not in self._scenes:
            traced = {name: options[name] for name in TRACED if name in options}
            full = self._load(traced, self.resolution)
            coarse_resolution = tuple(max(8, n // COARSE_DIVISOR) for n in self.resolution)
            coarse = self._load({**traced, "oversampling": COARSE_OVERSAMPLING},
                                coarse_resolution)
            self._scenes[key] = {"full": full, "coarse": coarse}
        return self._scenes[key]

    def _load(self, traced: dict, resolution: tuple[int, int]) -> mi.Scene:
        d = volume_scenes.volume_scene(self.volume, Camera().view, resolution,
                                       grid=self._grid, dynamic=True,
                                       **{**self.fixed, **traced})
        return mi.load_dict(d)

    def frame(self, state: ViewState, coarse: bool = False, seed: int = 0) -> tuple:
        """``(image[H, W, 4] float32, render seconds)`` of the state."""
        scene = self._scenes_for(state)["coarse" if coarse else "full"]
        resolution = tuple(scene.sensors()[0].film().size())
        if id(scene) not in self._traversed:
            self._traversed[id(scene)] = mi.traverse(scene)
        params = self._traversed[id(scene)]
        params["sensor.to_world"] = camera_to_world(self.volume, state.camera, resolution)
        params["key_light.to_world"] = light_to_world(self.volume, state.camera)
        params.update()
        options = state.options
        transfer = {k: options.get(k) for k in TRANSFER}
        if self._transfer.get(id(scene)) != transfer:  # an orbit keeps the function as is
            scene.integrator().set_transfer(**transfer)
            self._transfer[id(scene)] = transfer
        start = time.perf_counter()
        image = mi.render(scene, seed=seed)
        dr.eval(image)
        dr.sync_thread()
        return np.asarray(image, np.float32), time.perf_counter() - start
