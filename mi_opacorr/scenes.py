"""Scene dictionaries built in Python, including the embedded default scene.

The default scene is the paper's Marschner–Lobb setup (Fig. 7) at a small size: the 64^3 ML
grid on [-1, 1]^3, seen by an orthographic camera along -z that frames the cube, rendered with
deterministic pixel centres. The package generates its volume itself (no data files needed).
"""

from __future__ import annotations

import os
from pathlib import Path

from .volumes import EIGHT_BIT_MAX, marschner_lobb_grid, write_vol

#: Default scene settings (the paper's Fig. 7: 5x oversampling, 64^3 grid).
DEFAULT_GRID = 64
DEFAULT_RESOLUTION = 256
DEFAULT_OVERSAMPLING = 5
DEFAULT_CORRECTION = "newman"

#: Distance of the orthographic camera from the volume centre (outside the [-1, 1]^3 cube).
CAMERA_DISTANCE = 3.0


def cache_dir() -> Path:
    """Where generated volumes go: ``$MI_OPACORR_CACHE`` or ``~/.cache/mi-opacorr``."""
    root = os.environ.get("MI_OPACORR_CACHE") or Path.home() / ".cache" / "mi-opacorr"
    return Path(root)


def marschner_lobb_volume(n: int = DEFAULT_GRID, quantize: bool = True) -> Path:
    """Path of the generated ``n^3`` ML ``.vol`` file (written once, then reused)."""
    path = cache_dir() / f"marschner_lobb_{n}{'_u8' if quantize else '_f32'}.vol"
    if not path.exists():
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        write_vol(tmp, marschner_lobb_grid(n, quantize))
        tmp.replace(path)  # atomic: concurrent writers cannot leave a half-written file
    return path


def orthographic_sensor(resolution: int, distance: float = CAMERA_DISTANCE) -> dict:
    """Orthographic camera along -z framing x, y in [-1, 1], one ray per pixel centre."""
    import mitsuba as mi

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


def default_scene(
    resolution: int = DEFAULT_RESOLUTION,
    correction: str = DEFAULT_CORRECTION,
    oversampling: int = DEFAULT_OVERSAMPLING,
    grid: int = DEFAULT_GRID,
    **integrator: object,
) -> dict:
    """The embedded default scene as a ``mi.load_dict`` dictionary (a variant must be set)."""
    import mitsuba as mi

    return {
        "type": "scene",
        "integrator": {
            "type": "opacorr",
            "correction": correction,
            "oversampling": oversampling,
            "max_value": EIGHT_BIT_MAX,  # a = rho: the gold standard's opacity
            "volume": {
                "type": "gridvolume",
                "filename": str(marschner_lobb_volume(grid)),
                "to_world": mi.ScalarTransform4f().translate([-1.0, -1.0, -1.0]).scale(2.0),
            },
            **integrator,
        },
        "sensor": orthographic_sensor(resolution),
    }
