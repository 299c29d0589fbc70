"""Helpers the tests import (``from helpers import ...``): scene builders, rendering, rays."""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr.scenes import camera_rays
from mi_opacorr.timing import kernel_ir, march_kernels  # noqa: F401 (the tests' helpers)

__all__ = ["camera_rays", "empty_cornered_raw", "kernel_ir", "lanes", "march_kernel",
           "march_kernels", "render", "scene_dict", "volume_dict"]


def march_kernel(scene) -> dict:
    """The one kernel that marches the rays of ``mi.render(scene)`` (Dr.Jit's kernel
    history entry: hash, operation count, IR through :func:`kernel_ir`)."""
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        dr.eval(mi.render(scene))
        history = dr.kernel_history()
    (kernel,) = march_kernels(history, int(np.prod(scene.sensors()[0].film().size())))
    return kernel


def lanes(stack) -> list:
    """The rows of ``stack[N, width]`` (one voxel's N samples per column) as N float32
    device arrays gathered from one array: arrays made row by row from numpy make every
    call trace a new kernel (measured: an in-process cache miss, ~1 s of code generation
    per call for ``exact`` at N = 64), gathers from one array reuse it."""
    a = np.ascontiguousarray(stack, np.float32)
    flat, width = mi.Float(a.ravel()), a.shape[1]
    column = dr.arange(mi.UInt32, width)
    return [dr.gather(mi.Float, flat, column + j * width) for j in range(a.shape[0])]


def volume_dict(path, to_world=None) -> dict:
    out = {"type": "gridvolume", "filename": str(path)}
    if to_world is not None:
        out["to_world"] = to_world
    return out


def scene_dict(volume: dict, *, sensor: str = "orthographic", width: int = 16, height: int = 16,
               origin=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), **integrator) -> dict:
    """Scene with one opacorr integrator and a camera shooting one ray per pixel centre."""
    sensor_dict = {
        "type": sensor,
        "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=list(target),
                                                   up=[0.0, 1.0, 0.0]),
        "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
        "film": {"type": "hdrfilm", "width": width, "height": height,
                 "rfilter": {"type": "box"}, "pixel_format": "rgb"},
    }
    if sensor == "perspective":
        sensor_dict["fov"] = 40.0
    return {"type": "scene", "sensor": sensor_dict,
            "integrator": {"type": "opacorr", "volume": volume, **integrator}}



def render(scene) -> np.ndarray:
    """(H, W, 4) float64 array: R, G, B, opacity."""
    return np.array(mi.render(scene), np.float64)


def empty_cornered_raw(folder, dims: tuple[int, int, int], seed: int,
                       corner: tuple[int, int]):
    """A random 8-bit raw volume of ``dims`` (x, y, z) in ``folder`` whose first ``corner``
    = (z, y) layers are 0 across x (empty macro cells to skip); its path."""
    rng = np.random.default_rng(seed)
    data = (40 + 180 * rng.random(dims[::-1])).astype(np.uint8)
    data[:corner[0], :corner[1], :] = 0
    path = folder / "volume.raw"
    data.tofile(path)
    return path


def write_dicom_series(folder, values: np.ndarray, spacing, origin) -> None:
    """``values[z, y, x]`` as a DICOM series in ``folder``: one file a slice with its position
    (DICOM tags 0020,0032 etc.), as scanners write them (SimpleITK's writer)."""
    import locale

    import SimpleITK as sitk  # noqa: N813
    saved = locale.setlocale(locale.LC_ALL)  # GDCM's writer sets the C locale: ASCII text
    image = sitk.GetImageFromArray(values)
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    tags = {"0020|0037": "1\\0\\0\\0\\1\\0", "0018|0050": str(spacing[2]),
            "0008|0060": "CT", "0020|000e": "1.2.826.0.1.3680043.2.1125.1"}
    for k in range(values.shape[0]):
        plane = image[:, :, k]
        position = image.TransformIndexToPhysicalPoint((0, 0, k))
        for tag, value in {**tags, "0020|0032": "\\".join(map(str, position)),
                           "0020|0013": str(k)}.items():
            plane.SetMetaData(tag, value)
        writer.SetFileName(str(folder / f"slice{k:03d}.dcm"))
        writer.Execute(plane)
    locale.setlocale(locale.LC_ALL, saved)
