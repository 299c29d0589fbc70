"""Scene dictionaries built in Python, including the embedded default scene.

The default scene is the paper's Marschner–Lobb setup (Fig. 7) at a small size: the 64^3 ML
grid on [-1, 1]^3, seen by an orthographic camera along -z that frames the cube, rendered with
deterministic pixel centres. The package generates its volume itself (no data files needed).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import mitsuba as mi
import numpy as np

from . import datasets
from .parameters import DEFAULT_CORRECTION, SCENE_KEYS
from .volumes import EIGHT_BIT_MAX, marschner_lobb_grid, write_vol

#: Default scene settings (the paper's Fig. 7: 5x oversampling, 64^3 grid).
DEFAULT_GRID = 64
DEFAULT_RESOLUTION = 256
DEFAULT_OVERSAMPLING = 5

#: Distance of the orthographic camera from the volume centre (outside the [-1, 1]^3 cube).
CAMERA_DISTANCE = 3.0

#: Direction the default scene's key light travels (from above and left of the camera); only
#: the shaded transfer function uses it.
KEY_LIGHT_TRAVEL = (-0.6, -0.8, -2.0)

#: The ``opacorr`` parameters a scene may set besides ``volume`` (from the parameter table).
INTEGRATOR_PARAMETERS = SCENE_KEYS

#: What ``mi-opacorr render -D`` accepts for the embedded default scene.
DEFAULT_SCENE_PARAMETERS = ("resolution", "grid") + INTEGRATOR_PARAMETERS


#: The repository's scene files; the volumes they read are generated into GENERATED_DIR
#: (git-ignored).
SCENES_DIR = Path(__file__).resolve().parents[1] / "scenes"
GENERATED_DIR = SCENES_DIR / "generated"


def scene_path(name: str) -> Path:
    """Path of ``scenes/<name>.xml``."""
    return SCENES_DIR / f"{name}.xml"


def generated_dir() -> Path:
    """Where generated volumes go: ``scenes/generated`` in a checkout (the scene files read
    them from there), else ``$MI_OPACORR_CACHE`` or ``~/.cache/mi-opacorr``."""
    if SCENES_DIR.is_dir():
        return GENERATED_DIR
    return Path(os.environ.get("MI_OPACORR_CACHE") or Path.home() / ".cache" / "mi-opacorr")


def ensure_marschner_lobb(n: int = DEFAULT_GRID, quantize: bool = True) -> Path:
    """The generated ``n^3`` Marschner–Lobb ``.vol`` file (8-bit values unless not
    ``quantize``), written once and reused; ``scenes/marschner_lobb.xml`` reads the 64^3 one."""
    suffix = "" if quantize else "_f32"
    path = generated_dir() / f"marschner_lobb_{n}{suffix}.vol"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        write_vol(tmp, marschner_lobb_grid(n, quantize))
        tmp.replace(path)  # atomic: concurrent writers cannot leave a half-written file
    return path


def ensure_generated(name: str, folder: str | Path | None = None, force: bool = False) -> Path:
    """``scenes/generated/<name>.vol``, made if missing: ``marschner_lobb_<n>`` from the
    analytic function, a dataset of :data:`mi_opacorr.datasets.DATASETS` from the data folder
    (``folder``, ``$MI_OPACORR_DATA`` or ../shared/data; a clear error if it is not there)."""
    match = re.fullmatch(r"marschner_lobb_(\d+)(_f32)?", name)
    if match:
        path = generated_dir() / f"{name}.vol"
        if force:
            path.unlink(missing_ok=True)
        return ensure_marschner_lobb(int(match.group(1)), quantize=not match.group(2))
    if name not in datasets.DATASETS:
        raise datasets.DataError(f"no recipe for generated volume {name!r}; known: "
                                 "marschner_lobb_<n>, " + ", ".join(datasets.DATASETS))
    path = generated_dir() / f"{name}.vol"
    if force or not path.exists():
        data, _ = datasets.load_dataset(name, folder)  # raises before touching the old file
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        write_vol(tmp, data.astype(np.float32))
        tmp.replace(path)
    return path


def orthographic_sensor(resolution: int, distance: float = CAMERA_DISTANCE) -> dict:
    """Orthographic camera along -z framing x, y in [-1, 1], one ray per pixel centre."""
    return {
        "type": "orthographic",
        "to_world": mi.ScalarTransform4f().look_at(
            origin=[0.0, 0.0, distance], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0]
        ),
        "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
        "film": {
            "type": "hdrfilm",
            "width": resolution,
            "height": resolution,
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
    }


def orthographic_views(resolution: int, origins, ups) -> dict:
    """Orthographic cameras ``view0``, ``view1``, ... looking at the origin from ``origins``
    (one ray per pixel centre): the sensors of the inverse-rendering examples."""
    views = {}
    for i, (origin, up) in enumerate(zip(origins, ups, strict=True)):
        views[f"view{i}"] = {
            "type": "orthographic",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=[0, 0, 0],
                                                       up=list(up)),
            "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
            "film": {"type": "hdrfilm", "width": resolution, "height": resolution,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"}}
    return views


def default_scene(
    resolution: int = DEFAULT_RESOLUTION,
    correction: str = DEFAULT_CORRECTION,
    oversampling: int = DEFAULT_OVERSAMPLING,
    grid: int = DEFAULT_GRID,
    **integrator: object,
) -> dict:
    """The embedded default scene as a ``mi.load_dict`` dictionary (a variant must be set)."""
    return {
        "type": "scene",
        "integrator": {
            "type": "opacorr",
            "correction": correction,
            "oversampling": oversampling,
            "max_value": EIGHT_BIT_MAX,  # a = rho: the gold standard's opacity
            "volume": {
                "type": "gridvolume",
                "filename": str(ensure_marschner_lobb(grid)),
                "to_world": mi.ScalarTransform4f().translate([-1.0, -1.0, -1.0]).scale(2.0),
            },
            **integrator,
        },
        "sensor": orthographic_sensor(resolution),
        "key_light": {"type": "directional", "direction": list(KEY_LIGHT_TRAVEL)},
    }


def camera_rays(scene) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """World-space rays through the pixel centres of the scene's first sensor, as float64
    ``(origins[n, 3], directions[n, 3], (height, width))`` in row-major pixel order: the rays
    ``mi.render`` traces with a non-jittered 1-spp stratified sampler and a box filter."""
    sensor = scene.sensors()[0]
    width, height = sensor.film().crop_size()
    j, i = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    u, v = ((i + 0.5) / width).ravel(), ((j + 0.5) / height).ravel()
    if mi.variant().startswith("scalar"):  # no vectorized sample_ray: one ray at a time
        rays = [sensor.sample_ray(0.0, 0.0, mi.Point2f(float(a), float(b)),
                                  mi.Point2f(0.5, 0.5))[0] for a, b in zip(u, v, strict=True)]
        origins = np.array([list(r.o) for r in rays], np.float64)
        directions = np.array([list(r.d) for r in rays], np.float64)
    else:
        ray, _ = sensor.sample_ray(0.0, 0.0, mi.Point2f(u, v), mi.Point2f(0.5, 0.5))
        # An orthographic camera's directions may come back as one broadcast value.
        origins = np.broadcast_to(np.array(ray.o, np.float64).T, (u.size, 3)).copy()
        directions = np.broadcast_to(np.array(ray.d, np.float64).T, (u.size, 3)).copy()
    return origins, directions, (int(height), int(width))
