"""The ``opacorr`` integrator: oversampled volume ray casting with opacity correction.

This module defines its class against the Mitsuba variant active when it is imported; use
:func:`mi_opacorr.register` (which reloads it after a variant switch) rather than importing it
directly. The class reads its properties from :mod:`mi_opacorr.parameters`, and hands the
march to :mod:`mi_opacorr.march` (sampling and compositing), :mod:`mi_opacorr.grid` (the
volume) and :mod:`mi_opacorr.classification` (the transfer function).
"""

from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np

from . import (
    axis_views,
    calibration,
    differential,
    frozen_march,
    light_paths,
    march,
    parameters,
    planner,
    plans,
    ray_axes,
    read_strategies,
    self_shadows,
    surfaces,
    trace_constants,
    wavefront,
)
from .classification import (
    Constants,
    Model,
    classifier,
    scene_lights,
)
from .corrections import correction_for, sample_correction_for
from .grid import Grid, read_plugin_volume
from .parameters import PREINTEGRATED

#: Variant this module's class was defined for (Mitsuba binds Python plugins to one variant).
VARIANT = mi.variant()

#: ``sample()`` runs per pixel on plain Python floats in ``scalar_*`` variants.
IS_SCALAR = VARIANT.startswith("scalar")

#: Name of the accumulated-opacity AOV (an extra film channel after R, G, B).
OPACITY_AOV = "opacity"

NAN = float("nan")





class OpacorrIntegrator(mi.SamplingIntegrator):
    r"""
    .. _integrator-opacorr:

    Opacity-corrected oversampled volume ray casting (:monosp:`opacorr`)
    ---------------------------------------------------------------------

PARAMETER_TABLE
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
    unit step) the normal is zero and the sample gets the ambient term only. With
    ``self_shadows`` (``exact``, ``light_volume``: :mod:`mi_opacorr.self_shadows`) each delta
    light's irradiance is multiplied by the volume's transmittance from the sample toward
    it; ``off`` (the default) lights every sample unattenuated, as the paper.

    Degenerate voxels of ``newman`` and ``exact``: a zero unit sample gives ``p = 0`` (the voxel is
    skipped: a property of the method), an all-zero voxel gives ``p = 0``, and a voxel whose
    ``F(1) >= 0`` (e.g. ``a_1 = 1``) gives ``p = 1``. Opacities are clamped to [0, 1].

    Works with any sensor (orthographic, perspective, ...) and any variant; ``scalar_*``
    variants trace per pixel and are meant for debugging. A ``gridvolume``'s data may be
    updated through ``mi.traverse`` (key ``...integrator.volume.data``); the NaN/Inf check
    runs at load time only. An ``opacorr_grid`` (``mi_opacorr.compact_grid``) holds the data
    in its own type, 8- and 16-bit values packed in 8^3 bricks (1 or 2 bytes a voxel,
    lossless: the same images); its ``grid`` gradients come from lossless lookup tables
    within ``lookup_memory`` (in cache the float32 path's table), else on the fly; it is not
    traversed (not differentiable). Not supported: multi-channel grids, other volume
    plugins, participating media in the scene (the volume itself becomes one for
    ``volpath`` as ``opacorr_medium``: :mod:`mi_opacorr.medium`).

    The scene around the volume: a nested sampling integrator (a child ``<integrator>``,
    dict key ``nested``: ``path``, ``prb``, ``direct``, ``aov``, ...) says how everything
    that is not the volume is rendered. With ``scene_light = paths`` (the default) and a
    path tracer nested (``path``, ``prb``, ``prb_basic``), opacorr traces the light paths
    itself (:mod:`mi_opacorr.light_paths`): BSDF and emitter sampling with MIS and Russian
    roulette as ``prb.py``, the nested integrator's ``max_depth`` and ``rr_depth``; every
    path segment is marched through the volume up to its surface (``L += beta L_segment``,
    ``beta *= T_segment``) and every shadow ray multiplied by the volume's transmittance
    along it (the same corrected step, opacity only): the volume shadows the surfaces from
    every emitter and is seen in mirrors and through glass. Otherwise
    (:mod:`mi_opacorr.surfaces`, ``scene_light = composite`` or another nested kind) the
    nested integrator renders the surfaces alone and the volume is composited in front,
    ``L = L_volume + T L_nested``, the nested AOVs following. Either way each ray is marched
    only in front of its first surface and the opacity AOV is ``1 - T + T coverage``
    (coverage 1 where the camera ray meets a surface or an environment). Where a surface cuts
    a voxel, the samples at or behind it add nothing and those in front keep the
    corrections of the whole voxel (pre-integrated segments count when their back lies in
    front). A scene with shapes or an environment emitter and no nested integrator gets
    Mitsuba's default ``path``; a scene with neither traces no intersection. Delta emitters
    (directional, point, spot) light the volume's shading (unshadowed: the volume does not
    shadow itself); every emitter lights the surfaces.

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
    early termination included: voxels behind a ray's stop get none from that ray. Behind
    a nested integrator the volume's parameters stay differentiable along the camera
    segment and, with ``paths``, along every shadow ray (the paths replayed with the
    primal's random numbers); the rest is a constant (surfaces, emitters, BSDFs, the volume
    seen in a mirror, and self-shadows are not differentiated).
    The primal render (``mi.render`` without ``params``) traces the same kernel as before.

    Every choice above is fixed at trace time: the ray loop is one symbolic loop, the N
    samples of a voxel are unrolled in its body, no correction code is traced for ``none`` or
    ``N = 1``, no gradient code for ``gray`` (or ``shaded`` without lights), and each gradient
    scheme traces only its own lookups. The volume alone on LLVM is rendered in tiles, and
    its march is traced once and replayed on the next frames (``dr.freeze``,
    :mod:`mi_opacorr.frozen_march`; not with ``dynamic``), until something it reads from
    Python changes: bit for bit the traced frame.

    .. tabs::

        .. code-tab:: python

            'type': 'opacorr',
            'correction': 'lacroute',
            'oversampling': 5,
            'volume': {'type': 'gridvolume', 'filename': 'ml64.vol'}
    """


    #: Recognized by :func:`mi_opacorr.surfaces.read_nested` (no opacorr inside opacorr).
    is_opacorr = True
    # the transfer function's constants and model of a trace (mi_opacorr.trace_constants)
    _constants = trace_constants.constants
    _model = trace_constants.model

    def __init__(self, props: mi.Properties) -> None:
        super().__init__(props)
        self.volume, self.resolution = read_plugin_volume(props)
        self.nested = surfaces.read_nested(props)  # what renders the rest of the scene
        self._default_nested = None  # surfaces.DEFAULT_NESTED, made when a scene needs it
        self.grid = Grid(self.volume, self.resolution)
        data_max = self.grid.value_max()
        values = parameters.read(props.get, {
            "unit_step": lambda: min(self.grid.spacing()),
            "max_value": lambda: data_max if data_max > 0.0 else 1.0,
            "window_low": lambda: None, "window_high": lambda: None,  # from the histogram
        })
        for name, value in values.items():
            setattr(self, name, value)
        self._preintegrated = self.correction == PREINTEGRATED
        self._shaded = self.transfer == "shaded"
        self._tf = trace_constants.build_transfer_function(self)
        self._colored = self._shaded or self._tf.color is not None or self.dynamic
        if self.dynamic:
            trace_constants.dynamic_set_up(self)
        # how the grid is read (mi_opacorr.read_strategies, chosen by mi_opacorr.planner):
        # its corner table, and the grid scheme's [D, gradient] table or differences
        self._need = read_strategies.Need(self._shaded and self.gradient == "grid",
                                          self.lookup_memory)
        ranges = self.grid.macro_ranges()
        self._reads = planner.Reads(self.grid, self._need, self.read_strategy, not IS_SCALAR,
                                    f"shaded-{self.gradient}" if self._shaded else "gray",
                                    self.oversampling, plans.empty_share(self, ranges))
        # the tiled render's specializations to its rays (benchmarks time them off)
        self._corner_reuse = True
        self._axis_specialized = True
        self._row_words = True  # the face shift over packed words keeps its rows' words
        self._axis_twins = True  # renders along y or z march the grid re-stored along them
        self._sample_loop = True  # shaded renders reusing nothing may take samples one by one
        self._branch_skips = True  # skipping rays near an axis read a step only if not skipped
        self._row_skips = True  # skipping rays exactly along an axis read their row's bits
        self._gated_skips = True  # skipping rays near an axis look cells up once a cell
        self._lazy_shading = True  # shaded samples lit only where visible (classifier's lazy)
        self._develop_in_march = True  # one sample a pixel: the image scattered by the march
        self._rays_scattered = True  # the camera rays scattered into the tile order
        # the tiled render's march recorded once a configuration (mi_opacorr.frozen_march)
        self._frozen_march = frozen_march.FrozenMarch(not IS_SCALAR and not self.dynamic)
        self._warned_no_lights = False
        # properties that Mitsuba's own render handles (render() then leaves it the frame)
        self._mitsuba_render = self.ray_order == "rows" or any(
            name in props for name in ("samples_per_pass", "timeout"))
        self._parameters = trace_constants.traversable(self)  # what mi.traverse shows
        table = plans.segment_table(self) if self._preintegrated else None
        # Correction code is only traced where it changes something (none, N = 1).
        correct = None if self._preintegrated else correction_for(self.correction,
                                                                   self.oversampling)
        self._plan = march.Plan(self.grid, self.unit_step, self.oversampling,
                                self.sample_offset, self.jitter, self.termination_threshold,
                                self._colored, correct, table, self._shaded)
        if not self._preintegrated:
            self._plan.correct_sample = sample_correction_for(self.correction, self.oversampling)
        plans.install_empty_space(self, ranges)
        if self.self_shadows != "off" and not self._shaded:
            raise ValueError(f"opacorr: self_shadows '{self.self_shadows}' shades the samples "
                             f"of transfer 'shaded' only; set transfer = shaded or "
                             f"self_shadows = off")
        self._self_shadows = self_shadows.SelfShadows(self.self_shadows, self.shadow_step)
        self._axis_views = axis_views.AxisViews()  # the grid re-stored along y or z rays

    def set_transfer(self, opacity_points: str | None = None, color_points: str | None = None,
                     transfer_function: str | None = None, window_low: float | None = None,
                     window_high: float | None = None, max_value: float | None = None) -> None:
        """A new transfer function (as the properties of the same names: None is the
        default), checked by the parameter table. With ``dynamic`` the next render reuses
        its kernel; without, it traces one for the new constants."""
        trace_constants.set_transfer(self, opacity_points, color_points, transfer_function,
                                     window_low, window_high, max_value)
        # its empty cells follow the new function (dynamic: new cells, the same kernel)
        self._transfer_changed(self.grid.macro_ranges())
        self._self_shadows.forget()  # the light volumes are stale either way
        self._frozen_march.state_changed()

    def _transfer_changed(self, ranges: tuple) -> None:
        """The read plan of the new function's share of empty cells (the twins, read the old
        way, dropped where that changed), then its empty cells."""
        if self._reads.follow_transfer(plans.empty_share(self, ranges)):
            self._axis_views.forget()
        plans.install_empty_space(self, ranges)
        self._axis_views.transfer_changed(self)

    def _prepare_light(self, scene: mi.Scene) -> None:
        """``self_shadows = light_volume``: the directional lights' volumes, built before the
        render's trace (a build is a kernel of its own)."""
        if self._shaded:
            with dr.suspend_grad():
                self._self_shadows.prepare(self._plan, scene_lights(scene)[0],
                                           self._shadow_march)

    def _shadow_march(self, plan: march.Plan, ray: mi.Ray3f, sampler=None, active=True,
                      segments: bool = False, offset=None) -> mi.Float:
        """The volume's transmittance along a shadow ray with ``plan``
        (:func:`march.transmittance`): the transfer function's opacity, no shading, no corner
        cache (a self-shadow march inside the render keeps the render's own). ``segments``:
        read as ``plan``'s pre-integration table reads it (the render's own plan)."""
        constants = self._constants(attached=False)
        data = self.grid.data()
        model = dataclasses.replace(self._model(), shaded=False)
        if not segments:
            model = dataclasses.replace(model, segment_domain=None)
        gray = classifier(model, self.grid, data, constants)
        cache, self.grid.cache = self.grid.cache, None
        try:
            return march.transmittance(plan, gray, self._opacity(constants, data), sampler, ray,
                                       mi.Bool(active), offset)
        finally:
            self.grid.cache = cache

    def _settle_reads(self, scene: mi.Scene) -> None:
        """``auto``: the planner's choices (the read strategy; whether skipping pays where
        the empty cells leave it open), measured once on this machine (or read from its
        cache), before the first render, with the render's own march."""
        jitter = mi.Float(0.5) if self.jitter else None

        def march(ray):
            with dr.suspend_grad():
                return self._march(plans.render_plan(self, ray), scene, None, ray, mi.Bool(True),
                                   offset=jitter)

        # where y and z views march twins turned to x, a -z frame's march runs along x
        views = calibration.calibration_views(axis_views.applies(self))
        before = self._reads.strategy
        self._reads.settle(march, views)
        if self._reads.strategy is not before:  # twins made before read the old way
            self._axis_views.forget()
        plans.settle_skipping(self, march, views)

    @property
    def read_choice(self) -> dict:
        """How the grid is read and why (:func:`mi_opacorr.planner.describe`)."""
        return self._reads.choice

    @property
    def _packed(self):
        """The shaded ``grid`` scheme's table or gradient words of the read strategy."""
        return self._reads.packed

    @_packed.setter
    def _packed(self, table) -> None:
        self._reads.packed = table

    # ------------------------------------------------------------------ Mitsuba API

    def aov_names(self) -> list[str]:
        # traced light paths give the opacity alone; the composite adds the nested AOVs
        composited = self.nested is not None and self._path_depths(self.nested) is None
        return [OPACITY_AOV, *(self.nested.aov_names() if composited else [])]

    def _nested_for(self, scene: mi.Scene) -> mi.SamplingIntegrator | None:
        """The integrator behind the volume: the nested one, Mitsuba's default for a scene
        with shapes or an environment emitter, else None (nothing is traced for it)."""
        if self.nested is not None or not surfaces.needs_surfaces(scene):
            return self.nested
        if self._default_nested is None:
            self._default_nested = mi.load_dict(surfaces.DEFAULT_NESTED)
            mi.Log(mi.LogLevel.Info, "opacorr: the scene's shapes and environment are "
                   "rendered behind the volume by a default 'path' integrator; nest an "
                   "<integrator> in opacorr to choose another")
        return self._default_nested

    def traverse(self, callback: mi.TraversalCallback) -> None:
        callback.put("volume", self.volume, mi.ParamFlags.Differentiable)
        for name, value in self._parameters.items():
            callback.put(name, value, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys: list[str] | None = None) -> None:
        # the primal kernel's constants follow the traversed values (validated as in __init__)
        before = (self._tf, self.max_value)
        for name, value in self._parameters.items():
            current = [float(c) for c in np.ravel(np.asarray(dr.detach(value)))]
            if name in ("opacity_values", "color_values"):
                self._tf = trace_constants.tf_with(self, name, current)
                continue
            check = parameters.BY_NAME[name].check
            setattr(self, name, check(name, current if name == "base_color" else current[0]))
        if self._preintegrated and not self._tf.empty and (self._tf, self.max_value) != before:
            self._plan.table = plans.segment_table(self)  # the TF table follows the TF (and M)
        self.grid.refresh()
        if self._packed is not None and not self.grid.compact:  # they follow the data
            self._reads.install(self._reads.strategy)  # (packed words are not traversed)
        self._transfer_changed(self.grid.macro_ranges())  # the data or the TF changed
        self._self_shadows.forget()
        self._frozen_march.state_changed()

    def to_string(self) -> str:
        return parameters.describe(self)

    # ------------------------------------------------------------------ the primal render

    def render(self, scene: mi.Scene, sensor: int | mi.Sensor = 0, seed: int = 0,
               spp: int = 0, develop: bool = True, evaluate: bool = True) -> mi.TensorXf:
        """``mi.render``'s primal pass. The volume alone on LLVM: Mitsuba's camera rays,
        sampler draws and film, with the rays marched in 4 x 4-pixel packets inside 32 x 32
        tiles (:func:`mi_opacorr.wavefront.tile_order`; each pixel gets the rays and random
        numbers Mitsuba's row order gives it). Else Mitsuba's own render."""
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        self._settle_reads(scene)
        self._prepare_light(scene)
        if not plans.renders_in_tiles(self, scene, sensor, spp):
            return mi.SamplingIntegrator.render(self, scene, sensor, seed, spp, develop,
                                                evaluate)

        def march_rays(ray, sampler, offset):
            with ray_axes.frame(ray), self._axis_views.along(self, ray):
                plan = plans.render_plan(self, ray)  # reads the rays back: not recorded

                def march(ray, offset):
                    return self._march(plan, scene, sampler, ray, mi.Bool(True), offset=offset)

                return self._frozen_march(march, [self, plan], ray, offset, scene)

        return wavefront.render_in_tiles(march_rays, scene, sensor, seed, spp,
                                         self.aov_names(), self.jitter, develop, evaluate,
                                         self._develop_in_march, self._rays_scattered)

    def sample(
        self,
        scene: mi.Scene,
        sampler: mi.Sampler,
        ray: mi.RayDifferential3f,
        medium: mi.Medium = None,
        active: mi.Bool = True,
        **kwargs,  # absorbs unused arguments
    ) -> tuple[mi.Spectrum, mi.Bool, list[mi.Float]]:
        # the march (one symbolic loop, @dr.syntax) lives in mi_opacorr.march, the scene
        # around the volume in mi_opacorr.surfaces
        nested = self._nested_for(scene)
        depths = self._path_depths(nested)
        if depths is not None:  # opacorr traces the light paths (mi_opacorr.light_paths)
            L, A, _ = light_paths.trace(
                scene, sampler, ray, active, depths,
                lambda r, t_cut, a: self._segment(scene, sampler, r, a, t_cut),
                lambda r, a: self._shadow_march(self._plan, r, sampler, a, segments=True))
            return L, mi.Bool(True), [A]
        t_cut = None if nested is None else surfaces.first_surface(scene, ray, active)
        L, T = self._march(self._plan, scene, sampler, ray, active, t_cut)
        if nested is None:
            return mi.Spectrum(L), mi.Bool(True), [1.0 - T]
        L_nested, coverage, aovs = surfaces.nested_sample(nested, scene, sampler, ray, medium,
                                                          active)
        L, A = surfaces.composite(L, T, L_nested, coverage)
        return L, mi.Bool(True), [A, *aovs]

    def _path_depths(self, nested) -> tuple[int, int] | None:
        """The nested integrator's depths where opacorr traces its light paths
        (``scene_light = paths`` and a path tracer nested), else None (the composite)."""
        if nested is None or self.scene_light != "paths":
            return None
        return light_paths.path_depths(nested)

    def _segment(self, scene, sampler, ray, active, t_cut) -> tuple[mi.Spectrum, mi.Float]:
        """One path segment through the volume, in front of its surface: ``(L, T)``."""
        L, T = self._march(self._plan, scene, sampler, ray, active, t_cut)
        return mi.Spectrum(L), T

    def _march(self, plan: march.Plan, scene, sampler, ray, active, t_cut=None,
               offset=None) -> tuple:
        """The primal march of ``plan`` with the scene's transfer function (constants baked
        in): ``(L, T)`` per ray (``offset``: as :func:`mi_opacorr.march.clip_ray`)."""
        constants = self._constants(attached=False)
        data = self.grid.data()
        classify = self._classifier(scene, ray, constants, data, self._packed,
                                    lazy=self._lazy_shading)
        try:
            return march.primal(plan, classify, self._opacity(constants, data), sampler, ray,
                                active, t_cut, offset)
        finally:  # a trace that failed inside the loop must not leave its corner cache
            self.grid.cache = None

    def _classifier(self, scene, ray, constants: Constants, data, packed,
                    a_max: float = 1.0, lazy: bool = False):
        shadow = None
        if self._shaded and scene is not None:
            shadow = self._self_shadows.shadow(self._plan, scene_lights(scene)[0],
                                               self._shadow_march)
        return classifier(self._model(), self.grid, data, constants, scene=scene, ray=ray,
                          packed=packed, a_max=a_max,
                          on_no_lights=lambda: self._warn_no_lights(scene), shadow=shadow,
                          lazy=lazy)

    def _opacity(self, constants: Constants, data, a_max: float = 1.0):
        """The pre-integrated segments' front values: Eq 7's ramp, or the value normalized
        to the transfer function's table."""
        model = Model(False, "", 1.0, 1.0, True, 0.0)
        if self._preintegrated and not self._tf.empty:
            model = dataclasses.replace(self._model(), shaded=False)
        gray = classifier(model, self.grid, data, constants, a_max=a_max)
        return lambda g: gray(g, None)[0]

    def _warn_no_lights(self, scene: mi.Scene) -> None:
        """One line, once: a shaded volume with no delta emitter gets the ambient term."""
        if self._warned_no_lights:
            return
        self._warned_no_lights = True
        others = sorted({e.class_name() for e in scene.emitters()}) if scene else []
        shadows = (f", and self_shadows '{self.self_shadows}' has no light to shadow"
                   if self.self_shadows != "off" else "")
        if not others:
            mi.Log(mi.LogLevel.Warn, "opacorr: transfer 'shaded' without emitters in the "
                   f"scene: only the ambient term is rendered{shadows}; add a directional "
                   "emitter")
            return
        mi.Log(mi.LogLevel.Warn, "opacorr: transfer 'shaded' lights the volume's samples "
               "with directional, point and spot emitters; this scene's ("
               f"{', '.join(others)}) light its surfaces only, so the volume gets the "
               f"ambient term alone{shadows}; add a directional emitter")

    def eval_gradient(self, p: mi.Point3f) -> tuple[mi.Float, mi.Vector3f]:
        """Data value and its world-space gradient at world points ``p``, by the configured
        ``gradient`` scheme: what the shaded transfer function uses (for inspection)."""
        g = self.grid.world_to_grid(p)
        if self.gradient == "grid" and self._packed is None and not self.grid.compact:
            self._packed = read_strategies.Values().install(  # e.g. a gray integrator
                self.grid, read_strategies.Need(True, self.lookup_memory))
        # a NaN coordinate would become an out-of-bounds gather index: NaN in, NaN out
        finite = dr.isfinite(g.x) & dr.isfinite(g.y) & dr.isfinite(g.z)
        value, gradient = self.grid.value_and_gradient(
            self.grid.data(), dr.select(finite, g, 0.0), self.gradient, self._packed,
            self.gradient_step)
        return dr.select(finite, value, NAN), dr.select(finite, gradient, NAN)

    # ------------------------------------------------------- differentiable rendering

    def render_forward(self, scene: mi.Scene, params, sensor: int | mi.Sensor = 0,
                       seed: int = 0, spp: int = 0) -> mi.TensorXf:
        """Forward-mode derivative image (channels R, G, B, opacity) of a render with respect
        to the parameters with gradients set (``mi.render`` calls this)."""
        return differential.render(self, dr.ADMode.Forward, scene, sensor, seed, spp)

    def render_backward(self, scene: mi.Scene, params, grad_in: mi.TensorXf,
                        sensor: int | mi.Sensor = 0, seed: int = 0, spp: int = 0) -> None:
        """Reverse mode: accumulates ``grad_in`` (an image adjoint) into the gradients of the
        parameters with gradients enabled (``mi.render`` calls this)."""
        differential.render(self, dr.ADMode.Backward, scene, sensor, seed, spp, grad_in)

OpacorrIntegrator.__doc__ = OpacorrIntegrator.__doc__.replace(
    "PARAMETER_TABLE", parameters.rst_table())
