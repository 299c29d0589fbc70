"""The benchmarks' speed peer: VTK's CPU fixed-point ray caster
(``vtkFixedPointVolumeRayCastMapper``, the ``bench`` extra's ``vtk`` wheel, offscreen, no GPU),
set up as ``opacorr`` renders a scene: the grid's points on our voxel centres, trilinear, a gray
linear ramp (colour 0 -> 1, opacity 0 -> ``scale`` over ``0 .. value_max``: 8-bit data's
range, or 16-bit data's own) or a transfer function's points, Lacroute's
correction per unit step (``ScalarOpacityUnitDistance`` = our unit step) and a fixed sample
distance. VTK is imported when a caster is made, so the package does not need it.
"""

from __future__ import annotations

import numpy as np

#: Blinn–Phong coefficients of VTK's shaded caster in the benchmarks (ours: the defaults of
#: mi_opacorr.shading, but VTK lights its own quantized normals with a headlight).
VTK_SHADING = {"ambient": 0.1, "diffuse": 0.7, "specular": 0.2, "specular_power": 10.0}


class VtkCaster:
    """One VTK volume, its mapper, property and an offscreen ``resolution``² window."""

    def __init__(self, data_zyx: np.ndarray, spacing, origin, scale: float, unit: float,
                 resolution: int, value_max: float = 255.0, opacity_points=None,
                 color_points=None) -> None:
        import vtk  # the optional peer (bench extra)
        from vtk.util import numpy_support

        self.vtk, self.numpy_support, self.resolution = vtk, numpy_support, resolution
        self.unit = unit
        wide = np.asarray(data_zyx).dtype == np.uint16  # 16-bit data stays 16-bit
        # VTK borrows the buffer
        self.data = np.ascontiguousarray(data_zyx, np.uint16 if wide else np.uint8)
        image = vtk.vtkImageData()
        image.SetDimensions(*self.data.shape[::-1])
        image.SetSpacing(*spacing)
        image.SetOrigin(*origin)  # voxel (0, 0, 0)'s centre
        image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(
            self.data.ravel(), deep=False,
            array_type=vtk.VTK_UNSIGNED_SHORT if wide else vtk.VTK_UNSIGNED_CHAR))
        self.mapper = vtk.vtkFixedPointVolumeRayCastMapper()
        self.mapper.SetInputData(image)
        self.mapper.SetAutoAdjustSampleDistances(0)
        self.mapper.SetLockSampleDistanceToInputSpacing(0)
        self.mapper.SetImageSampleDistance(1.0)
        # the ramp, or a transfer function's points (data value, opacity / r, g, b)
        color = vtk.vtkColorTransferFunction()
        for x, r, g, b in color_points or ((0.0, 0.0, 0.0, 0.0), (value_max, 1.0, 1.0, 1.0)):
            color.AddRGBPoint(x, r, g, b)
        opacity = vtk.vtkPiecewiseFunction()
        for x, a in opacity_points or ((0.0, 0.0), (value_max, scale)):
            opacity.AddPoint(x, a)
        self.prop = vtk.vtkVolumeProperty()
        self.prop.SetColor(color)
        self.prop.SetScalarOpacity(opacity)
        self.prop.SetInterpolationTypeToLinear()
        self.prop.SetScalarOpacityUnitDistance(unit)  # Lacroute per unit step, like ours
        self.prop.SetAmbient(VTK_SHADING["ambient"])
        self.prop.SetDiffuse(VTK_SHADING["diffuse"])
        self.prop.SetSpecular(VTK_SHADING["specular"])
        self.prop.SetSpecularPower(VTK_SHADING["specular_power"])
        self.prop.ShadeOff()
        self.volume = vtk.vtkVolume()
        self.volume.SetMapper(self.mapper)
        self.volume.SetProperty(self.prop)
        self.renderer = vtk.vtkRenderer()
        self.renderer.AddVolume(self.volume)
        self.renderer.SetBackground(0.0, 0.0, 0.0)
        self.window = vtk.vtkRenderWindow()
        self.window.SetOffScreenRendering(1)
        self.window.AddRenderer(self.renderer)
        self.window.SetSize(resolution, resolution)

    def look(self, target, position, up, half_height: float) -> None:
        """An orthographic camera (VTK's parallel projection) ``half_height`` tall."""
        camera = self.renderer.GetActiveCamera()
        camera.ParallelProjectionOn()
        camera.SetFocalPoint(*target)
        camera.SetPosition(*position)
        camera.SetViewUp(*up)
        camera.SetParallelScale(half_height)
        self.renderer.ResetCameraClippingRange()

    def set_oversampling(self, n: int) -> None:
        self.mapper.SetSampleDistance(self.unit / n)

    def set_shading(self, shaded: bool) -> None:
        self.prop.SetShade(int(shaded))

    def render(self) -> None:
        self.volume.Modified()  # no cached image: every call ray casts again
        self.window.Render()

    def image(self) -> np.ndarray:
        """The gray image (red channel), top row first (VTK's rows start at the bottom)."""
        values = self.vtk.vtkFloatArray()
        r = self.resolution
        self.window.GetRGBAPixelData(0, 0, r - 1, r - 1, 1, values)
        rgba = self.numpy_support.vtk_to_numpy(values).reshape(r, r, 4)
        return rgba[::-1, :, 0].astype(np.float64)
