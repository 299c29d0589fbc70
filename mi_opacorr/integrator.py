"""The ``opacorr`` integrator: oversampled volume ray casting with opacity correction.

This module defines its class against the Mitsuba variant active when it is imported; use
:func:`mi_opacorr.register` (which reloads it after a variant switch) rather than importing it
directly.
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from . import preintegration, shading
from .corrections import CORRECTION_FUNCTIONS, CORRECTIONS, correct_none
from .geometry import volume_to_local, voxel_spacing

#: Variant this module's class was defined for (Mitsuba binds Python plugins to one variant).
VARIANT = mi.variant()

#: ``sample()`` runs per pixel on plain Python floats in ``scalar_*`` variants.
IS_SCALAR = VARIANT.startswith("scalar")

TRANSFERS = ("gray", "shaded")

#: Not a per-voxel correction: each segment between consecutive samples is integrated exactly
#: for linearly varying data, from a table (:mod:`mi_opacorr.preintegration`).
PREINTEGRATED = "preintegrated"

#: Every value of ``correction``.
MODES = (*CORRECTIONS, PREINTEGRATED)

#: Default accumulated opacity at which a ray stops (early ray termination).
DEFAULT_TERMINATION_THRESHOLD = 0.99

#: Default correction mode: the paper's method (irrelevant at the default oversampling of 1).
DEFAULT_CORRECTION = "newman"

#: Default position of the unit sample in its unit step: voxel centres for axis-aligned rays.
DEFAULT_SAMPLE_OFFSET = 0.5

#: Name of the accumulated-opacity AOV (an extra film channel after R, G, B).
OPACITY_AOV = "opacity"

INF = float("inf")
NAN = float("nan")

#: Transfer-function parameters exposed by ``mi.traverse`` (differentiable).
DIFFERENTIABLE_PARAMETERS = ("max_value", "ambient", "diffuse", "specular", "base_color")

#: Upper clamp of sample opacities in the differential passes only: 1 - 2^-24, the largest
#: float32 below 1. Lacroute's ``1 - (1 - a)^(1/N)`` and the pre-integration warp
#: ``(1 - s)^(1/3)`` have infinite slopes at 1, so their derivatives are taken there.
DIFFERENTIAL_A_MAX = 1.0 - 2.0**-24


@dataclasses.dataclass
class _Constants:
    """Transfer-function constants of one trace: Python floats (literals in the primal
    kernel) or the traversed Dr.Jit values (attached in the differential passes)."""

    inv_max: object
    ambient: object
    diffuse: object
    specular: object
    base_color: object


class OpacorrIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-opacorr:

    Opacity-corrected oversampled volume ray casting (:monosp:`opacorr`)
    ---------------------------------------------------------------------

    .. pluginparameters::

     * - volume
       - |volume|
       - The grid volume to render: a nested ``gridvolume`` named ``volume`` holding one
         channel of data values as stored (e.g. 0..255 for 8-bit CT), placed in the world by
         its ``to_world``. Required.

     * - correction
       - |string|
       - Opacity correction of the oversampled samples: ``none`` (raw per-voxel opacity
         ``a``), ``lacroute`` (``a' = 1 - (1 - a)^(1/N)`` per sample; on the LLVM backend by
         short polynomials for ``log2`` and ``exp2 - 1``, a few ulps), ``newman`` (Lee &
         Newman: all N samples of a voxel scaled by one ``p`` from the quadratic fit of
         ``F(p) = prod_i (1 - p a_i) - (1 - a_1)``), ``exact`` (the same with the exact
         root of ``F``: 9 safeguarded Newton steps, ``|p - p*| <= 1e-6`` in float32 for
         N <= 64) or ``geometric`` (one ``p`` per voxel as in ``newman``, but for Lacroute's
         voxel transparency ``(prod_i (1 - a_i))^(1/N)``, so it converges as N grows on
         Marschner-Lobb, not on dense CT; ceil(N/4) log, two exp and 1 Newton step per
         voxel, the last sample fixes the transparency
         exactly), or ``preintegrated`` (no per-voxel correction: every segment between
         consecutive samples, of length ``unit_step / N``, is integrated exactly for data
         varying linearly along it, looked up bilinearly in a table built at load; the
         segments tile the clipped ray from its entry point, so ``sample_offset`` does not
         apply; gray and shaded), or a name registered with
         ``mi_opacorr.register_correction`` before the scene is loaded. (Default: ``newman``)

     * - preintegration_resolution
       - |int|
       - Entries per axis of the ``preintegrated`` table (front value x back value), on a grid
         warped towards full opacity; 256 keeps its error below 1e-4. (Default: 256)

     * - jitter
       - |bool|
       - Jittered ray starts: each ray's unit samples sit at ``t_enter + (k + xi) unit_step``
         for every ``k`` that keeps them inside the box, ``xi`` in [0, 1) drawn from the
         sampler (replacing ``sample_offset``), so that several samples per pixel average out
         wood-grain banding (an unbiased estimate of the box integral per unit step). With
         the example scenes' non-jittered stratified sampler the K draws of a pixel are the K
         stratum midpoints (at 1 spp: 1/2). (Default: false)

     * - oversampling
       - |int|
       - Samples per unit step, ``N >= 1``. The first of the N samples is the unit sample.
         With ``N = 1`` every correction gives the plain unit-sampled render. (Default: 1)

     * - unit_step
       - |float|
       - Length of one unit step (one voxel) in world units; opacities are defined per unit
         step. (Default: the smallest voxel spacing of the volume)

     * - sample_offset
       - |float|
       - Position of the unit sample inside its unit step, as a fraction in [0, 1): unit
         sample ``k`` lies at ``t_enter + (k + sample_offset) unit_step``. 0.5 puts the unit
         samples of axis-aligned rays on voxel centres; with 0 the N samples of each unit step
         tile the box exactly, so ``lacroute`` converges to the continuous integral as N grows
         (with 0.5 its limit is that integral shifted by half a step). (Default: 0.5)

     * - max_value
       - |float|
       - Data value ``M`` that maps to full opacity and intensity. (Default: the maximum of
         the grid, or 1 for an all-zero grid)

     * - transfer
       - |string|
       - Transfer function: ``gray`` (paper Eq. 7: ``C = a = clip(D / M, 0, 1)``) or
         ``shaded`` (paper Eq. 8: opacity ``a = clip(D / M, 0, 1)``, colour from Blinn–Phong
         reflection with the data gradient as the normal, lit by the scene's emitters; see
         below). (Default: ``gray``)

     * - gradient
       - |string|
       - Gradient of the ``shaded`` transfer function: ``grid`` (the paper's scheme 1: central
         differences at the 8 surrounding grid points, trilinearly interpolated; precomputed
         at load) or ``sample`` (scheme 2: central differences of the interpolated field at
         the sample point, 6 extra lookups). (Default: ``grid``)

     * - gradient_step
       - |float|
       - Step of the ``sample`` scheme's central differences, in voxels (> 0). With 1 the two
         schemes are the same function inside the volume (trilinear interpolation commutes
         with differencing); they differ in the outer voxel layer. (Default: 1)

     * - ambient
       - |float|
       - Blinn–Phong ambient coefficient ``k_a >= 0``. (Default: 0.1)

     * - diffuse
       - |float|
       - Diffuse coefficient ``k_d >= 0``. (Default: 0.7)

     * - specular
       - |float|
       - Specular coefficient ``k_s >= 0``. (Default: 0.2)

     * - shininess
       - |float|
       - Specular exponent (> 0). (Default: 20)

     * - base_color
       - |rgb| or |float|
       - Colour multiplying the ambient and diffuse terms. (Default: 1, white)

     * - two_sided
       - |bool|
       - Light both sides of a gradient (``|n . l|``), as volume renderers usually do: a
         gradient's sign depends on which side of a feature a sample lies. (Default: true)

     * - termination_threshold
       - |float|
       - Early ray termination: a ray stops after the voxel at which its accumulated opacity
         reaches this value; 1 disables it. Must lie in (0, 1]. (Default: 0.99)

    Emission–absorption ray casting of one grid volume, composited front to back,
    ``I = sum_i C_i a_i prod_{j<i} (1 - a_j)``, on a black background. Each camera ray is
    clipped to the volume's box, which holds ``round(length / unit_step)`` unit steps; unit
    sample ``k`` lies at ``t_enter + (k + sample_offset) unit_step`` and its ``N`` samples at
    ``+ j unit_step / N``, ``j = 0..N-1``. Data are trilinearly
    interpolated with Mitsuba's cell-centred convention (clamped at the outer voxel centres).

    Output: RGB = composited intensity (gray), plus an AOV channel ``opacity`` holding the
    accumulated opacity ``1 - T`` (``mi.render`` returns channels R, G, B, opacity).

    Shading (``transfer = shaded``): each sample's colour is
    ``C = base (k_a + k_d sum_l E_l |n . w_l|) + k_s sum_l E_l |n . h_l|^shininess`` with the
    normal ``n = -grad D / |grad D|`` in world space (correct for anisotropic and rotated
    voxels), ``w_l`` the direction towards light ``l``, ``E_l`` its irradiance and ``h_l``
    the half vector with the view direction. Lights are the scene's emitters: ``directional``
    (evaluated once per ray) and ``point``/``spot`` (evaluated at every sample); other
    emitters raise an error. Without emitters only the ambient term is traced (and a warning
    logged). Where the gradient vanishes (a change of the normalized data below 1e-6 per
    unit step) the normal is zero and the sample gets the ambient term only.

    Degenerate voxels of ``newman`` and ``exact``: a zero unit sample gives ``p = 0`` (the voxel is
    skipped: a property of the method), an all-zero voxel gives ``p = 0``, and a voxel whose
    ``F(1) >= 0`` (e.g. ``a_1 = 1``) gives ``p = 1``. Opacities are clamped to [0, 1].

    Works with any sensor (orthographic, perspective, ...) and any variant; ``scalar_*``
    variants trace per pixel and are meant for debugging. The volume's data may be updated
    through ``mi.traverse`` (key ``...integrator.volume.data``); the NaN/Inf check runs at
    load time only. Not supported: multi-channel grids, other volume plugins, media or
    surfaces in the scene (they are ignored).

    Differentiable rendering (JIT variants): ``mi.render(scene, params)`` differentiates in
    reverse (``dr.backward``) and forward (``dr.forward``) mode with respect to the grid data
    (``integrator.volume.data``) and the traversed transfer parameters ``max_value``,
    ``ambient``, ``diffuse``, ``specular`` and ``base_color``, for every correction and N.
    It uses path replay (as Mitsuba's ``prb``): a primal pass without AD, then a second march
    that recomputes each voxel with AD and propagates its share of the derivative at once,
    so memory does not grow with the number of steps. Each correction is differentiated as
    evaluated (the fit and root of ``newman``, the Newton steps of ``exact`` and
    ``geometric``, the bilinear table of ``preintegrated``); the ``grid`` gradient scheme's
    per-voxel gradients are rebuilt with AD from the data. Opacities are clamped to
    ``1 - 2^-24`` in the differential passes only, where Lacroute's correction and the
    table's warp have infinite slopes at 1. Gradients are those of the render as computed,
    early termination included: voxels behind a ray's stop get none from that ray.
    The primal render (``mi.render`` without ``params``) traces the same kernel as before.

    Every choice above is fixed at trace time: the ray loop is one symbolic loop, the N
    samples of a voxel are unrolled in its body, no correction code is traced for ``none`` or
    ``N = 1``, no gradient code for ``gray`` (or ``shaded`` without lights), and each gradient
    scheme traces only its own lookups.

    .. tabs::

        .. code-tab:: python

            'type': 'opacorr',
            'correction': 'lacroute',
            'oversampling': 5,
            'volume': {'type': 'gridvolume', 'filename': 'ml64.vol'}
    """

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)

        # --------------------------- Volume --------------------------------
        self.volume = props.get("volume", None)
        if self.volume is None:
            raise ValueError(
                "opacorr: parameter 'volume' is required: nest a <volume type=\"gridvolume\" "
                "name=\"volume\"> (dict key 'volume') in the integrator"
            )
        if not isinstance(self.volume, mi.Volume) or "data" not in mi.traverse(self.volume):
            raise ValueError(
                f"opacorr: parameter 'volume' must be a gridvolume, got {self.volume!r}"
            )
        grid = np.asarray(mi.traverse(self.volume)["data"], np.float32)
        if grid.ndim != 4 or grid.shape[-1] != 1:
            raise ValueError(
                "opacorr: parameter 'volume' must hold a single-channel grid, got data of "
                f"shape {grid.shape} (z, y, x, channels)"
            )
        bad = ~np.isfinite(grid)
        if bad.any():
            z, y, x, _ = np.argwhere(bad)[0]
            raise ValueError(
                f"opacorr: parameter 'volume' holds {int(bad.sum())} NaN/Inf values "
                f"(first at z={z}, y={y}, x={x}); the data must be finite"
            )
        self.resolution = tuple(int(n) for n in grid.shape[2::-1])  # (nx, ny, nz)
        self.to_local = volume_to_local(self.volume)
        if IS_SCALAR:
            self._scalar_data = mi.traverse(self.volume)["data"].array

        # --------------------------- Parameters ----------------------------
        self.correction = props.get("correction", DEFAULT_CORRECTION)
        allowed = (*CORRECTION_FUNCTIONS, PREINTEGRATED)  # built-in, registered, preintegrated
        if self.correction not in allowed:
            raise ValueError(
                f"opacorr: unknown correction {self.correction!r}; allowed values: "
                + ", ".join(allowed)
            )
        self.transfer = props.get("transfer", "gray")
        if self.transfer not in TRANSFERS:
            raise ValueError(
                f"opacorr: unknown transfer {self.transfer!r}; allowed values: "
                + ", ".join(TRANSFERS)
            )
        self.oversampling = props.get("oversampling", 1)
        if isinstance(self.oversampling, bool) or not isinstance(self.oversampling, int) or (
            self.oversampling < 1
        ):
            raise ValueError(
                "opacorr: parameter 'oversampling' must be an integer >= 1 (samples per "
                f"unit step), got {self.oversampling!r}"
            )
        self.unit_step = float(props.get("unit_step", min(voxel_spacing(self.to_local,
                                                                        self.resolution))))
        if not (self.unit_step > 0.0 and np.isfinite(self.unit_step)):
            raise ValueError(
                f"opacorr: parameter 'unit_step' must be a finite length > 0 in world units, "
                f"got {self.unit_step!r}"
            )
        self.sample_offset = float(props.get("sample_offset", DEFAULT_SAMPLE_OFFSET))
        if not 0.0 <= self.sample_offset < 1.0:
            raise ValueError(
                "opacorr: parameter 'sample_offset' must lie in [0, 1) (fraction of the unit "
                f"step), got {self.sample_offset!r}"
            )
        data_max = float(grid.max())
        self.max_value = float(props.get("max_value", data_max if data_max > 0.0 else 1.0))
        if not (self.max_value > 0.0 and np.isfinite(self.max_value)):
            raise ValueError(
                f"opacorr: parameter 'max_value' must be a finite value > 0, got "
                f"{self.max_value!r}"
            )
        self.termination_threshold = float(
            props.get("termination_threshold", DEFAULT_TERMINATION_THRESHOLD)
        )
        if not 0.0 < self.termination_threshold <= 1.0:
            raise ValueError(
                "opacorr: parameter 'termination_threshold' must lie in (0, 1] (1 disables "
                f"early ray termination), got {self.termination_threshold!r}"
            )

        self.gradient = props.get("gradient", shading.DEFAULT_GRADIENT)
        if self.gradient not in shading.GRADIENT_SCHEMES:
            raise ValueError(
                f"opacorr: unknown gradient {self.gradient!r}; allowed values: "
                + ", ".join(shading.GRADIENT_SCHEMES)
            )
        self.gradient_step = _positive(
            "gradient_step", props.get("gradient_step", shading.DEFAULT_GRADIENT_STEP),
            "a step in voxels")
        self.ambient = _non_negative("ambient", props.get("ambient", shading.DEFAULT_AMBIENT))
        self.diffuse = _non_negative("diffuse", props.get("diffuse", shading.DEFAULT_DIFFUSE))
        self.specular = _non_negative("specular",
                                      props.get("specular", shading.DEFAULT_SPECULAR))
        self.shininess = _positive("shininess",
                                   props.get("shininess", shading.DEFAULT_SHININESS),
                                   "the specular exponent")
        self.base_color = _color("base_color", props.get("base_color", 1.0))
        self.two_sided = props.get("two_sided", True)
        if not isinstance(self.two_sided, bool):
            raise ValueError(
                f"opacorr: parameter 'two_sided' must be a boolean, got {self.two_sided!r}"
            )
        self.preintegration_resolution = props.get("preintegration_resolution",
                                                   preintegration.DEFAULT_RESOLUTION)
        if isinstance(self.preintegration_resolution, bool) or not isinstance(
            self.preintegration_resolution, int
        ) or self.preintegration_resolution < 2:
            raise ValueError(
                "opacorr: parameter 'preintegration_resolution' must be an integer >= 2 (table "
                f"entries per axis), got {self.preintegration_resolution!r}"
            )
        self.jitter = props.get("jitter", False)
        if not isinstance(self.jitter, bool):
            raise ValueError(f"opacorr: parameter 'jitter' must be a boolean, got "
                             f"{self.jitter!r}")
        self._preintegrated = self.correction == PREINTEGRATED
        self._table = None
        if self._preintegrated:
            table = preintegration.table(1.0 / self.oversampling,
                                         self.preintegration_resolution)
            self._table = _device_array(table.reshape(-1, 2))
        self._shaded = self.transfer == "shaded"
        self._packed = None
        if self._shaded and self.gradient == "grid":
            self._packed = self._pack_value_gradient(grid)
        self._warned_no_lights = False
        # Traversable copies of the transfer-function parameters (JIT variants): the primal
        # kernel bakes the Python floats in, the differential passes read these.
        self._parameters = {} if IS_SCALAR else {
            name: mi.Color3f(*self.base_color) if name == "base_color"
            else mi.Float(getattr(self, name)) for name in DIFFERENTIABLE_PARAMETERS}

        # ---------------------- Trace-time specialization ------------------
        # Correction code is only traced where it changes something.
        uses_correction = self.oversampling > 1 and self.correction not in ("none",
                                                                            PREINTEGRATED)
        self._correct = CORRECTION_FUNCTIONS[self.correction] if uses_correction else correct_none
        self._terminates = self.termination_threshold < 1.0
        nx, ny, nz = self.resolution
        # Flat-index strides of the x, y, z axes, and the offsets of the +x, +y, +z cell
        # corners (0 along an axis of one voxel, where both corners coincide).
        self._axis_strides = (1, nx, nx * ny)
        self._strides = (int(nx > 1), nx * int(ny > 1), nx * ny * int(nz > 1))

    # ------------------------------------------------------------------ Mitsuba API

    def aov_names(self) -> list[str]:
        return [OPACITY_AOV]

    def traverse(self, callback: mi.TraversalCallback) -> None:
        callback.put("volume", self.volume, mi.ParamFlags.Differentiable)
        for name, value in self._parameters.items():
            callback.put(name, value, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys: list[str] | None = None) -> None:
        # the primal kernel's constants follow the traversed values (validated as in __init__)
        for name, value in self._parameters.items():
            current = [float(c) for c in np.ravel(np.asarray(dr.detach(value)))]
            if name == "base_color":
                self.base_color = _color("base_color", current)
            elif name == "max_value":
                self.max_value = _positive("max_value", current[0], "a data value")
            else:
                setattr(self, name, _non_negative(name, current[0]))
        if IS_SCALAR:
            self._scalar_data = mi.traverse(self.volume)["data"].array
        if self._packed is not None:  # the precomputed gradients follow the data
            self._packed = self._pack_value_gradient(
                np.asarray(mi.traverse(self.volume)["data"], np.float32))

    def to_string(self) -> str:
        fields = [
            f"correction = {self.correction!r}",
            f"oversampling = {self.oversampling}",
            f"unit_step = {self.unit_step:g}",
            f"sample_offset = {self.sample_offset:g}",
            f"max_value = {self.max_value:g}",
            f"transfer = {self.transfer!r}",
        ]
        if self._shaded:
            fields += [
                f"gradient = {self.gradient!r}",
                f"ambient, diffuse, specular = {self.ambient:g}, {self.diffuse:g}, "
                f"{self.specular:g}",
                f"shininess = {self.shininess:g}",
                f"base_color = {list(self.base_color)}",
                f"two_sided = {self.two_sided}",
            ]
        if self._preintegrated:
            fields.append(f"preintegration_resolution = {self.preintegration_resolution}")
        fields += [
            f"jitter = {self.jitter}",
            f"termination_threshold = {self.termination_threshold:g}",
            f"resolution = {list(self.resolution)}",
        ]
        return "OpacorrIntegrator[\n" + "".join(f"  {f},\n" for f in fields) + "]"

    @dr.syntax
    def sample(
        self,
        scene: mi.Scene,
        sampler: mi.Sampler,
        ray: mi.RayDifferential3f,
        medium: mi.Medium = None,
        active: mi.Bool = True,
        **kwargs,  # absorbs unused arguments
    ) -> tuple[mi.Spectrum, mi.Bool, list[mi.Float]]:
        step = self.unit_step
        sub_step = step / self.oversampling
        constants = self._constants(attached=False)
        inv_max = constants.inv_max
        data = self._grid_data()
        # Shaded transfer function: lights and view direction, set up once per ray.
        shade = self._shader(scene, ray, constants) if self._shaded else None
        o, d, t_enter, n_voxels, offset = self._ray_setup(sampler, ray, active)
        table = self._table

        # ------------------------- Loop state ------------------------------
        L = mi.Spectrum(0.0) if self._shaded else mi.Float(0.0)  # composited intensity
        T = mi.Float(1.0)                           # transmittance in front of the sample
        k = mi.UInt32(0)                            # index of the current unit step (voxel)
        active = mi.Bool(active) & (n_voxels > 0)   # rays still marching
        # preintegrated: value at the front of the next segment
        s_front = mi.Float(0.0)
        if dr.hint(self._preintegrated, mode="scalar"):
            # a ray that misses the box has t_enter = inf, and o + inf * 0 = NaN would become
            # an out-of-bounds gather index (the clip in _trilinear does not catch NaN)
            t_front = dr.select(active, t_enter + offset * step - sub_step, 0.0)
            s_front = self._sample(data, o, d, t_front, inv_max, None)[0]

        while dr.hint(active, label="opacorr"):
            # ---------------- The N samples of voxel k ----------------------
            t_unit = t_enter + (mi.Float(k) + offset) * step
            samples = [self._sample(data, o, d, t_unit + j * sub_step, inv_max, shade)
                       for j in range(self.oversampling)]

            # ---------------- Front-to-back compositing ---------------------
            if dr.hint(self._preintegrated, mode="scalar"):
                for s_back, color in samples:
                    alpha, emission = self._segment(table, s_front, s_back)
                    # gray: the table's exact emission; shaded: the back sample's colour
                    L += T * (alpha * color if self._shaded else emission)
                    T *= 1.0 - alpha
                    s_front = s_back
            else:
                α_c = self._correct([sample[0] for sample in samples])
                for (_, color), a_c in zip(samples, α_c, strict=True):
                    L += (T * a_c) * color
                    T *= 1.0 - a_c

            k += 1
            active &= k < n_voxels
            if dr.hint(self._terminates, mode="scalar"):
                active &= T > 1.0 - self.termination_threshold

        return mi.Spectrum(L), mi.Bool(True), [1.0 - T]

    def _constants(self, attached: bool) -> _Constants:
        if not attached:
            return _Constants(1.0 / self.max_value, self.ambient, self.diffuse, self.specular,
                              mi.Color3f(*self.base_color))
        p = self._parameters
        return _Constants(dr.rcp(p["max_value"]), p["ambient"], p["diffuse"], p["specular"],
                          p["base_color"])

    # ------------------------------------------------------- differentiable rendering

    def render_forward(self, scene: mi.Scene, params, sensor: int | mi.Sensor = 0,
                       seed: int = 0, spp: int = 0) -> mi.TensorXf:
        """Forward-mode derivative image (channels R, G, B, opacity) of a render with respect
        to the parameters with gradients set (``mi.render`` calls this)."""
        return self._render_differential(dr.ADMode.Forward, scene, sensor, seed, spp)

    def render_backward(self, scene: mi.Scene, params, grad_in: mi.TensorXf,
                        sensor: int | mi.Sensor = 0, seed: int = 0, spp: int = 0) -> None:
        """Reverse mode: accumulates ``grad_in`` (an image adjoint) into the gradients of the
        parameters with gradients enabled (``mi.render`` calls this)."""
        self._render_differential(dr.ADMode.Backward, scene, sensor, seed, spp, grad_in)

    def _render_differential(self, mode: dr.ADMode, scene: mi.Scene, sensor, seed: int,
                             spp: int, grad_in=None):
        """Path replay (Vicini et al. 2021, as Mitsuba's ``prb``): a primal pass without AD
        gives each ray's radiance and opacity, then :meth:`_replay` re-marches the ray and
        differentiates one voxel at a time, so memory does not grow with the ray length."""
        if IS_SCALAR:
            raise RuntimeError("opacorr: differentiable rendering needs a JIT variant "
                               "(llvm_ad_rgb or cuda_ad_rgb), not " + VARIANT)
        from mitsuba.python.ad.integrators.common import ADIntegrator

        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        film = sensor.film()
        with dr.suspend_grad():
            sampler, spp = ADIntegrator.prepare(self, sensor, seed, spp, self.aov_names())
            ray, weight, pos = ADIntegrator.sample_rays(self, scene, sensor, sampler)

            def splat(value, aovs):
                # as SamplingIntegrator::render: the ray weight scales the colour, not the AOV
                block = film.create_block()
                block.set_coalesce(block.coalesce() and spp >= 4)
                ADIntegrator._splat_to_block(block, film, pos, value=value,
                                             weight=mi.Float(1.0), alpha=mi.Float(1.0),
                                             aovs=aovs, wavelengths=ray.wavelengths)
                film.put_block(block)
                return film.develop()

            δL, δA = None, None
            if mode == dr.ADMode.Backward:
                # adjoint radiance per ray: differentiate the splatting and weight division
                with dr.resume_grad():
                    L1 = dr.full(mi.Spectrum, 1.0, dr.width(ray))
                    A1 = dr.ones(mi.Float, dr.width(ray))
                    dr.enable_grad(L1, A1)
                    image = splat(L1 * weight, [A1])
                    dr.set_grad(image, grad_in)
                    dr.enqueue(dr.ADMode.Backward, image)
                    dr.traverse(dr.ADMode.Backward)
                    δL, δA = dr.grad(L1), dr.grad(A1)
                film.clear()
            L, _, aovs = self.sample(scene, sampler.clone(), ray, None, mi.Bool(True))
            dL, dA = self._replay(mode, scene, sampler, ray, L, aovs[0], δL, δA,
                                  mi.Bool(True))
            if mode == dr.ADMode.Forward:
                return splat(dL * weight, [dA])
            dr.eval()
            return None

    @dr.syntax
    def _replay(self, mode: dr.ADMode, scene: mi.Scene, sampler: mi.Sampler, ray: mi.Ray3f,
                L: mi.Spectrum, opacity: mi.Float, δL, δA, active: mi.Bool) -> tuple:
        """The adjoint march. Voxel ``v`` composites to ``(E_v, alpha_v)`` (its samples
        front to back as if in front of it were empty), and the ray to
        ``L = sum_v T_v E_v``, ``T_{v+1} = T_v (1 - alpha_v)``, so for any parameter

            dL = sum_v T_v dE_v - R_v d alpha_v / (1 - alpha_v),

        ``R_v`` the radiance behind voxel v (the primal ``L`` minus what the replay has
        composited so far); the opacity AOV likewise with ``E_v = alpha_v``. Each voxel's
        ``(E_v, alpha_v)`` is recomputed with AD from the grid data and the transfer
        parameters, so every correction (the fit and root of ``newman``, the Newton steps of
        ``exact`` and ``geometric``, the table lookups of ``preintegrated``) is differentiated
        as evaluated. Returns the forward derivatives (zeros in backward mode)."""
        forward = mode == dr.ADMode.Forward
        step = self.unit_step
        sub_step = step / self.oversampling
        data = self._grid_data()
        with dr.resume_grad():  # the constants and the grid scheme's table carry AD
            constants = self._constants(attached=True)
            packed = None
            if self._shaded and self.gradient == "grid":
                packed = self._pack_value_gradient_jit(data)
            shade = (self._shader(scene, ray, constants, packed, DIFFERENTIAL_A_MAX)
                     if self._shaded else None)
            if forward:
                # derivatives of what is computed outside the loop must exist before it:
                # forward propagation may not cross into the loop's isolated AD scope
                dr.forward_to(constants.inv_max, *([] if packed is None else [packed]),
                              flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        o, d, t_enter, n_voxels, offset = self._ray_setup(sampler, ray, active)
        table = self._table

        L_rem = mi.Spectrum(dr.detach(L)) if self._shaded else mi.Float(dr.detach(L).x)
        A_rem = mi.Float(dr.detach(opacity))
        dL = mi.Spectrum(0.0) if self._shaded else mi.Float(0.0)
        dA = mi.Float(0.0)
        weight_L = mi.Spectrum(0.0) if forward else mi.Spectrum(δL)
        if not self._shaded:
            weight_L = dr.sum(weight_L)  # gray: R = G = B
        weight_A = mi.Float(0.0) if forward else mi.Float(δA)
        T = mi.Float(1.0)
        k = mi.UInt32(0)
        active = mi.Bool(active) & (n_voxels > 0)

        while dr.hint(active, label="opacorr_adjoint"):
            t_unit = t_enter + (mi.Float(k) + offset) * step
            with dr.resume_grad():
                samples = [self._sample(data, o, d, t_unit + j * sub_step, constants.inv_max,
                                        shade, DIFFERENTIAL_A_MAX)
                           for j in range(self.oversampling)]
                alphas, terms = self._voxel_parts(data, o, d, t_unit - sub_step, constants,
                                                  table, samples)
                E = mi.Spectrum(0.0) if self._shaded else mi.Float(0.0)
                transparency = mi.Float(1.0)
                for alpha, term in zip(alphas, terms, strict=True):
                    E += transparency * term
                    transparency *= 1.0 - alpha
            kept = dr.detach(transparency)
            L_rem -= T * dr.detach(E)
            A_rem -= T * (1.0 - kept)
            with dr.resume_grad():
                ratio = dr.select(kept > 0.0, transparency / dr.select(kept > 0.0, kept, 1.0),
                                  0.0)
                L_voxel = T * E + L_rem * ratio
                A_voxel = T * (1.0 - transparency) + A_rem * ratio
                if dr.hint(forward, mode="scalar"):
                    dL_voxel, dA_voxel = dr.forward_to(L_voxel, A_voxel)  # one traversal
                    dL += dL_voxel
                    dA += dA_voxel
                else:
                    adjoint = weight_L * L_voxel
                    dr.backward_from((dr.sum(adjoint) if self._shaded else adjoint)
                                     + weight_A * A_voxel,
                                     flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            for alpha in alphas:  # the primal's transmittance, factor by factor
                T *= 1.0 - dr.detach(alpha)
            k += 1
            active &= k < n_voxels
            if dr.hint(self._terminates, mode="scalar"):
                active &= T > 1.0 - self.termination_threshold

        return mi.Spectrum(dL), dA

    def _voxel_parts(self, data, o, d, t_front, constants: _Constants, table,
                     samples: list) -> tuple[list, list]:
        """Per sample of one voxel: its corrected opacity and its colour term (the emission
        in front of which nothing lies), as the primal composites them."""
        if self._preintegrated:
            s_front = self._sample(data, o, d, t_front, constants.inv_max, None,
                                   DIFFERENTIAL_A_MAX)[0]
            alphas, terms = [], []
            for s_back, color in samples:
                alpha, emission = self._segment(table, s_front, s_back)
                alphas.append(alpha)
                terms.append(alpha * color if self._shaded else emission)
                s_front = s_back
            return alphas, terms
        alphas = self._correct([sample[0] for sample in samples])
        return alphas, [a_c * color for (_, color), a_c in zip(samples, alphas, strict=True)]

    def _pack_value_gradient_jit(self, data):
        """:meth:`_pack_value_gradient` traced from the flat ``data`` (so it carries AD):
        central differences inside, one-sided at the border, 0 along an axis of one voxel."""
        n = dr.width(data)
        index = dr.arange(mi.UInt32, n)
        columns = [data]
        for size, stride in zip(self.resolution, self._axis_strides, strict=True):
            if size == 1:
                columns.append(dr.zeros(mi.Float, n))
                continue
            coordinate = (index // stride) % size
            has_lo, has_hi = coordinate > 0, coordinate < size - 1
            lo = dr.select(has_lo, index - stride, index)
            hi = dr.select(has_hi, index + stride, index)
            span = mi.Float(mi.UInt32(has_lo) + mi.UInt32(has_hi))
            columns.append((dr.gather(mi.Float, data, hi) - dr.gather(mi.Float, data, lo))
                           / span)
        packed = dr.zeros(mi.Float, 4 * n)
        for c, column in enumerate(columns):
            dr.scatter(packed, column, 4 * index + c)
        return packed

    def _ray_setup(self, sampler: mi.Sampler, ray: mi.Ray3f, active: mi.Bool) -> tuple:
        """The ray in grid coordinates, its clipped interval, its number of unit steps and the
        unit sample's offset in its step: what the primal and the adjoint march share."""
        step = self.unit_step
        # g = local * resolution - 1/2: voxel centres at integers; t stays in world units.
        o, d = self._ray_to_grid(ray)
        t_enter, t_exit = _box_interval(o, d, self.resolution)
        t_enter = dr.maximum(t_enter, 0.0)
        t_exit = dr.minimum(t_exit, ray.maxt)
        n_voxels = mi.UInt32(
            dr.select(t_exit > t_enter, dr.floor((t_exit - t_enter) / step + 0.5), 0.0)
        )
        # Position of the unit sample in its step: fixed, or per ray from the sampler.
        offset = sampler.next_1d(active) if self.jitter else self.sample_offset
        if self.jitter and not self._preintegrated:
            # every unit sample inside the box, (k + xi) step < length: then each unit step
            # of the box holds one uniformly placed sample and the estimate is unbiased
            n_voxels = mi.UInt32(dr.select(t_exit > t_enter, dr.maximum(
                dr.ceil((t_exit - t_enter) / step - offset), 0.0), 0.0))
        if self._preintegrated:
            # Segments tile the clipped ray from its entry (shifted by the jitter, if on):
            # the front of the first at t_enter, the backs one sub-step apart.
            offset = (offset if self.jitter else 0.0) + 1.0 / self.oversampling
        return o, d, t_enter, n_voxels, offset

    # ------------------------------------------------------------------ helpers

    def _grid_data(self):
        """The grid values as a flat array, read at render time so updates apply."""
        if IS_SCALAR:
            return self._scalar_data
        return mi.traverse(self.volume)["data"].array

    def _ray_to_grid(self, ray: mi.Ray3f) -> tuple[mi.Point3f, mi.Vector3f]:
        """World ray -> grid coordinates (affine, constants baked in at trace time)."""
        G = np.diag(list(self.resolution) + [1.0]) @ self.to_local
        G[:3, 3] -= 0.5
        ow = (ray.o.x, ray.o.y, ray.o.z)
        dw = (ray.d.x, ray.d.y, ray.d.z)
        o = [_affine_row(G[i], ow, float(G[i, 3])) for i in range(3)]
        d = [_affine_row(G[i], dw, 0.0) for i in range(3)]
        return mi.Point3f(*o), mi.Vector3f(*d)

    def _sample(self, data, o: mi.Point3f, d: mi.Vector3f, t: mi.Float, inv_max, shade,
                a_max: float = 1.0):
        """Opacity and colour of the sample at ray parameter ``t``: ``a = clip(D / M, 0, a_max)``
        (``a_max`` < 1 only in the differential passes), colour ``a`` (gray) or from ``shade``
        (see :meth:`_shader`)."""
        g = o + t * d
        if shade is None:
            a = dr.clip(self._trilinear(data, g) * inv_max, 0.0, a_max)
            return a, a
        return shade(data, g, t, inv_max)

    def _segment(self, table, s_front: mi.Float, s_back: mi.Float) -> tuple[mi.Float, mi.Float]:
        """``(alpha, I)`` of the segment from ``s_front`` to ``s_back`` (normalized values):
        bilinear lookup at the warped coordinates ``1 - (1 - s)^(1/3)``."""
        resolution = self.preintegration_resolution
        last = resolution - 1.0
        index = mi.UInt32(0)
        frac = []
        for value, stride in ((s_front, resolution), (s_back, 1)):
            x = (1.0 - dr.cbrt(1.0 - value)) * last
            x0 = dr.minimum(dr.floor(x), last - 1.0)
            frac.append(x - x0)
            index += mi.UInt32(x0) * stride
        f_front, f_back = frac
        v0 = dr.lerp(_gather2(table, index), _gather2(table, index + 1), f_back)
        v1 = dr.lerp(_gather2(table, index + resolution),
                     _gather2(table, index + resolution + 1), f_back)
        v = dr.lerp(v0, v1, f_front)
        return v[0], v[0] * v[1]  # the table holds (alpha, mean colour I / alpha)

    def _shader(self, scene: mi.Scene, ray: mi.Ray3f, constants: _Constants, packed=None,
                a_max: float = 1.0):
        """The shaded transfer function for this ray: ``shade(data, g, t, inv_max) -> (a, C)``,
        with the coefficients of ``constants`` and the grid scheme's ``packed`` table (the
        precomputed one if None).

        Only what the scene uses is traced: no gradient without lights, one gradient scheme,
        directional lights once per ray, positional lights per sample."""
        directional, positional = self._lights(scene)
        base = constants.base_color
        if not directional and not positional:
            if not self._warned_no_lights:
                mi.Log(mi.LogLevel.Warn, "opacorr: transfer 'shaded' without emitters in the "
                       "scene: only the ambient term is rendered; add a directional emitter")
                self._warned_no_lights = True
            def shade_ambient(data, g, t, inv_max):
                # the product is formed here, not once per ray, so that in forward mode it
                # lies inside the loop's AD scope (in the primal it folds to a literal)
                a = dr.clip(self._trilinear(data, g) * inv_max, 0.0, a_max)
                return a, base * constants.ambient

            return shade_ambient

        it = dr.zeros(mi.Interaction3f)
        it.p = ray.o
        it.time = ray.time
        view = -ray.d
        fixed_lights = [(w, E, shading.half_vector(w, view))
                        for w, E in (_light_at(emitter, it) for emitter in directional)]
        min_length_sq = (shading.ZERO_GRADIENT * self.max_value / self.unit_step) ** 2

        def shade(data, g, t, inv_max):
            value, world_gradient = self._value_and_gradient(data, g, packed)
            a = dr.clip(value * inv_max, 0.0, a_max)
            normal = shading.outward_normal(world_gradient, min_length_sq)
            lights = list(fixed_lights)
            if positional:
                at = dr.zeros(mi.Interaction3f)
                at.p = ray(t)
                at.time = ray.time
                lights += [_light_at(emitter, at) for emitter in positional]
            color = shading.blinn_phong(normal, view, lights, base, constants.ambient,
                                        constants.diffuse, constants.specular, self.shininess,
                                        self.two_sided)
            return a, color

        return shade

    def eval_gradient(self, p: mi.Point3f) -> tuple[mi.Float, mi.Vector3f]:
        """Data value and its world-space gradient at world points ``p``, by the configured
        ``gradient`` scheme: what the shaded transfer function uses (for inspection)."""
        G = np.diag(list(self.resolution) + [1.0]) @ self.to_local
        pw = (p.x, p.y, p.z) if not IS_SCALAR else tuple(p)
        g = mi.Point3f(*(_affine_row(G[i], pw, float(G[i, 3] - 0.5)) for i in range(3)))
        if self.gradient == "grid" and self._packed is None:  # e.g. a gray integrator
            self._packed = self._pack_value_gradient(
                np.asarray(mi.traverse(self.volume)["data"], np.float32))
        # a NaN coordinate would become an out-of-bounds gather index: NaN in, NaN out
        finite = dr.isfinite(g.x) & dr.isfinite(g.y) & dr.isfinite(g.z)
        value, gradient = self._value_and_gradient(self._grid_data(),
                                                   dr.select(finite, g, 0.0))
        return dr.select(finite, value, NAN), dr.select(finite, gradient, NAN)

    def _value_and_gradient(self, data, g: mi.Point3f, packed=None
                            ) -> tuple[mi.Float, mi.Vector3f]:
        """Data value and world-space gradient at grid coordinates ``g`` (``packed``: the grid
        scheme's ``[D, gradient]`` table, the precomputed one if None)."""
        if self.gradient == "grid":
            packed = self._packed if packed is None else packed
            value_gradient = self._trilinear(packed, g, _gather4)
            value = value_gradient[0]
            index_gradient = (value_gradient[1], value_gradient[2], value_gradient[3])
        else:
            value = self._trilinear(data, g)
            index_gradient = self._sample_gradient(data, g)
        # d/d(world) = J^T d/d(grid), J = d(grid)/d(world): anisotropic and rotated voxels
        jacobian = self._grid_jacobian()
        world_gradient = mi.Vector3f(*(_affine_row(jacobian[:, k], index_gradient, 0.0)
                                       for k in range(3)))
        return value, world_gradient

    def _lights(self, scene: mi.Scene) -> tuple[list, list]:
        """The scene's emitters, split into directional and positional (point, spot) ones."""
        directional, positional = [], []
        for emitter in scene.emitters():
            flags = emitter.flags()
            if mi.has_flag(flags, mi.EmitterFlags.DeltaDirection):
                directional.append(emitter)
            elif mi.has_flag(flags, mi.EmitterFlags.DeltaPosition):
                positional.append(emitter)
            else:
                name = str(emitter).split("[", 1)[0]
                raise ValueError(
                    f"opacorr: transfer 'shaded' is lit by directional, point and spot "
                    f"emitters; the scene has a {name} (remove it or use transfer 'gray')"
                )
        return directional, positional

    def _grid_jacobian(self) -> np.ndarray:
        """``d(grid coordinates) / d(world)``, 3x3: gradients go to world space by its
        transpose."""
        return (np.diag(list(self.resolution) + [1.0]) @ self.to_local)[:3, :3]

    def _pack_value_gradient(self, grid: np.ndarray):
        """``[D, dD/dx, dD/dy, dD/dz]`` per voxel (index units), flat: a corner's value and
        gradient share one cache line."""
        values = np.asarray(grid, np.float64)[..., 0]
        packed = np.concatenate([values[..., None], shading.central_differences(values)], -1)
        return _device_array(packed.reshape(-1, 4))

    def _sample_gradient(self, data, g: mi.Point3f) -> list:
        """Scheme 2: central differences of the interpolated field at ``g`` with a step of
        ``gradient_step`` voxels, clamped to the outer voxel centres (one-sided there)."""
        out = []
        for axis, n in enumerate(self.resolution):
            if n == 1:
                out.append(0.0)
                continue
            x = dr.clip(g[axis], 0.0, n - 1.0)
            hi = dr.minimum(x + self.gradient_step, n - 1.0)
            lo = dr.maximum(x - self.gradient_step, 0.0)
            g_hi, g_lo = list(g), list(g)
            g_hi[axis], g_lo[axis] = hi, lo
            difference = self._trilinear(data, mi.Point3f(*g_hi)) - \
                self._trilinear(data, mi.Point3f(*g_lo))
            out.append(difference / (hi - lo))  # hi > lo wherever n > 1
        return out

    def _trilinear(self, data, g: mi.Point3f, gather=None):
        """Trilinear interpolation of the flat grid at grid coordinates ``g`` (own gathers:
        as fast as ``volume.eval_1`` and the same convention, clamped at outer centres).
        ``g`` must not be NaN: the clip does not catch it and the gather would be unchecked."""
        gather = gather or _gather
        index = mi.UInt32(0)
        frac = []
        for axis, (n, stride) in enumerate(zip(self.resolution, self._axis_strides,
                                               strict=True)):
            x = dr.clip(g[axis], 0.0, n - 1.0)
            x0 = dr.minimum(dr.floor(x), max(n - 2.0, 0.0))
            frac.append(x - x0)
            index += mi.UInt32(x0) * stride
        fx, fy, fz = frac
        sx, sy, sz = self._strides

        def lerp_x(i):
            return dr.lerp(gather(data, i), gather(data, i + sx), fx)

        c0 = dr.lerp(lerp_x(index), lerp_x(index + sy), fy)
        c1 = dr.lerp(lerp_x(index + sz), lerp_x(index + sz + sy), fy)
        return dr.lerp(c0, c1, fz)


def _gather(data, index):
    if IS_SCALAR:
        return data[int(index)]
    return dr.gather(mi.Float, data, index)


def _device_array(rows: np.ndarray):
    """A ``[n, k]`` float table as a flat Dr.Jit array (numpy rows in scalar variants).

    Copied into memory Dr.Jit allocated itself: an array wrapping numpy's buffer may be
    flagged unaligned, and then k-float packet gathers fall back to k separate gathers."""
    rows = np.ascontiguousarray(rows, np.float32)
    if IS_SCALAR:
        return rows
    values = mi.Float(rows.ravel())
    owned = dr.zeros(mi.Float, dr.width(values))
    dr.scatter(owned, values, dr.arange(mi.UInt32, dr.width(values)))
    dr.eval(owned)
    return owned


def _gather2(table, index):
    if IS_SCALAR:
        return mi.Array2f(*table[int(index)])
    return dr.gather(mi.Array2f, table, index)


def _gather4(packed, index):
    if IS_SCALAR:
        return mi.Array4f(*packed[int(index)])
    return dr.gather(mi.Array4f, packed, index)


def _light_at(emitter: mi.Emitter, it: mi.Interaction3f) -> tuple:
    """(direction towards the light, irradiance) of a delta emitter seen from ``it``."""
    ds, irradiance = emitter.sample_direction(it, mi.Point2f(0.5), True)
    return ds.d, irradiance


def _positive(name: str, value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
        0.0 < value < INF
    ):
        raise ValueError(f"opacorr: parameter {name!r} ({what}) must be a finite number > 0, "
                         f"got {value!r}")
    return float(value)


def _non_negative(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
        0.0 <= value < INF
    ):
        raise ValueError(f"opacorr: parameter {name!r} must be a finite number >= 0, "
                         f"got {value!r}")
    return float(value)


def _color(name: str, value) -> tuple[float, float, float]:
    """An RGB parameter: ``<rgb>``, 3 numbers (a list, or a string ``"r, g, b"``) or one
    number (gray)."""
    try:
        if isinstance(value, str):
            rgb = [float(c) for c in value.replace(",", " ").split()]
            rgb = rgb * 3 if len(rgb) == 1 else rgb
        elif isinstance(value, int | float):
            rgb = [float(value)] * 3
        else:
            rgb = [float(c) for c in value]
    except (TypeError, ValueError):
        rgb = []
    if isinstance(value, bool) or len(rgb) != 3 or not all(0.0 <= c < INF for c in rgb):
        raise ValueError(f"opacorr: parameter {name!r} must be an RGB colour (<rgb>, 3 "
                         f"numbers or one, or \"r, g, b\") with finite components >= 0, got "
                         f"{value!r}")
    return tuple(rgb)


def _affine_row(row: np.ndarray, v: tuple, offset: float):
    """``row[:3] . v + offset``, skipping zero coefficients (axis-aligned volumes)."""
    out = offset
    for c, x in zip(row[:3], v, strict=True):
        if c != 0.0:
            out = dr.fma(float(c), x, out)
    return out


def _box_interval(o: mi.Point3f, d: mi.Vector3f, resolution) -> tuple[mi.Float, mi.Float]:
    """Slab test against the grid box ``[-1/2, n - 1/2]^3``; rays parallel to a slab are
    handled explicitly (no ``0 * inf``). Returns ``(t_enter, t_exit)``, empty if enter >= exit."""
    t_lo, t_hi = mi.Float(-INF), mi.Float(INF)
    for axis, n in enumerate(resolution):
        lo, hi = -0.5, n - 0.5
        oa, da = o[axis], d[axis]
        parallel = da == 0.0
        inv = 1.0 / dr.select(parallel, 1.0, da)
        ta, tb = (lo - oa) * inv, (hi - oa) * inv
        inside = (oa >= lo) & (oa <= hi)
        t_lo = dr.maximum(t_lo, dr.select(parallel, dr.select(inside, -INF, INF),
                                          dr.minimum(ta, tb)))
        t_hi = dr.minimum(t_hi, dr.select(parallel, dr.select(inside, INF, -INF),
                                          dr.maximum(ta, tb)))
    return t_lo, t_hi
