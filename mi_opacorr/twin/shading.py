"""Float64 twin of :mod:`mi_opacorr.shading` and the shaded classifier of
:mod:`mi_opacorr.classification`: normals, lights and Blinn–Phong colours."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def outward_normal(gradient: np.ndarray, min_length: float) -> np.ndarray:
    """``-g / |g|``, the zero vector where ``|g| <= min_length``."""
    length = np.linalg.norm(gradient, axis=-1, keepdims=True)
    ok = length > min_length
    return np.where(ok, -gradient / np.where(ok, length, 1.0), 0.0)


@dataclass
class Shading:
    """Parameters of the shaded transfer function (see :mod:`mi_opacorr.shading`).
    ``lights`` holds ``(direction the light travels, irradiance RGB)`` of directional lights
    (Mitsuba's ``directional`` emitter), ``point_lights`` ``(position, intensity RGB)``."""

    lights: list
    point_lights: list = ()
    gradient: str = "grid"
    gradient_step: float = 1.0
    ambient: float = 0.1
    diffuse: float = 0.7
    specular: float = 0.2
    shininess: float = 20.0
    base_color: tuple = (1.0, 1.0, 1.0)
    two_sided: bool = True
    zero_gradient: float = 1e-6
    #: ``self_shadows = exact``: the shadow march's step in unit steps (None: off)
    shadow_step: float | None = None


def lights_at(points: np.ndarray, shading: Shading) -> list:
    """``(unit direction towards the light, irradiance)`` of every light at world points."""
    out = []
    for travel, irradiance in shading.lights:
        w = -np.asarray(travel, np.float64)
        out.append((w / np.linalg.norm(w), np.asarray(irradiance, np.float64)))
    for position, intensity in shading.point_lights:
        to_light = np.asarray(position, np.float64) - points
        dist_sq = np.sum(to_light**2, axis=-1, keepdims=True)
        out.append((to_light / np.sqrt(dist_sq), np.asarray(intensity, np.float64) / dist_sq))
    return out


def blinn_phong(normal: np.ndarray, view: np.ndarray, lights: list,
                shading: Shading) -> np.ndarray:
    """Sample colours ``[..., 3]`` for unit normals (or zero), unit view vectors and the
    ``lights`` of :func:`lights_at`."""
    base = np.asarray(shading.base_color, np.float64)
    diffuse_sum = np.zeros(np.shape(normal)[:-1] + (3,))
    specular_sum = np.zeros(np.shape(normal)[:-1] + (3,))
    for w, E in lights:
        h = w + view
        h = h / np.linalg.norm(h, axis=-1, keepdims=True)
        n_dot_l = np.sum(normal * w, axis=-1)
        n_dot_h = np.sum(normal * h, axis=-1)
        if shading.two_sided:
            lit_l, lit_h = np.abs(n_dot_l), np.abs(n_dot_h)
        else:
            lit_l = np.maximum(n_dot_l, 0.0)
            lit_h = np.where(n_dot_l > 0.0, np.maximum(n_dot_h, 0.0), 0.0)
        diffuse_sum = diffuse_sum + lit_l[..., None] * E
        specular_sum = specular_sum + (lit_h ** shading.shininess)[..., None] * E
    return base * (shading.ambient + shading.diffuse * diffuse_sum) + \
        shading.specular * specular_sum
