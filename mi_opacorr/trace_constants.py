"""The transfer function as a trace sees it: its constants and its model.

:func:`constants` gives the values a kernel reads (Python floats baked into the primal
kernel, or the traversed Dr.Jit values of the differential passes; long piecewise-linear
functions as tables), :func:`model` what is fixed at load (lighting, gradient scheme, the
control points' data values), :func:`tf_with` the function with traversed control values.
Functions of the ``opacorr`` integrator's state.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from . import parameters, shading, transfer
from .classification import TF_DIRECT_MAX_POINTS, TF_TABLE_SIZE, Constants, Model, tabulate


def tf_with(integrator, name: str, values: list[float]) -> transfer.TransferFunction:
    """The transfer function with traversed control values (checked like the points)."""
    if name == "opacity_values":
        xs = [x for x, _ in integrator._tf.opacity]
        rows = transfer.parse_points(name, [v for pair in zip(xs, values, strict=True)
                                            for v in pair], 2)
        return transfer.TransferFunction(rows, integrator._tf.color)
    xs = [row[0] for row in integrator._tf.color]
    flat = [v for k, x in enumerate(xs) for v in (x, *values[3 * k:3 * k + 3])]
    return transfer.TransferFunction(integrator._tf.opacity,
                                     transfer.parse_points(name, flat, 4))


def constants(integrator, attached: bool, gathered: bool = False) -> Constants:
    """The transfer function's constants: Python floats, literals in the primal kernel, or
    (``attached``) the traversed values the differential passes differentiate."""
    tf, it = integrator._tf, integrator
    if not attached and it.dynamic:
        return dynamic_constants(it)
    if not attached:
        opacity = None if tf.opacity is None else [a for _, a in tf.opacity]
        color = None if tf.color is None else [mi.Color3f(*row[1:]) for row in tf.color]
        return Constants(1.0 / it.max_value, it.ambient, it.diffuse, it.specular,
                         mi.Color3f(*it.base_color), *tabulated(it, opacity, color))
    p = integrator._parameters

    def value(name, i):
        return dr.gather(mi.Float, p[name], mi.UInt32(i))

    opacity = None if tf.opacity is None else [value("opacity_values", i)
                                               for i in range(len(tf.opacity))]
    color = None if tf.color is None else [
        mi.Color3f(*(value("color_values", 3 * i + c) for c in range(3)))
        for i in range(len(tf.color))]
    if gathered:  # every scalar read by a gather where it is used (inside a nested loop)
        def scalar(name):
            return dr.gather(mi.Float, p[name], mi.UInt32(0))
        return Constants(dr.rcp(scalar("max_value")), scalar("ambient"), scalar("diffuse"),
                         scalar("specular"), p["base_color"],
                         *tabulated(integrator, opacity, color))
    return Constants(dr.rcp(p["max_value"]), p["ambient"], p["diffuse"], p["specular"],
                     p["base_color"], *tabulated(integrator, opacity, color))


def tabulated(integrator, opacity, color) -> tuple:
    """Long transfer functions as tables (classification.TF_DIRECT_MAX_POINTS); scalar
    variants keep the direct code (no arrays to tabulate into)."""
    tf = integrator._tf
    if integrator.grid.scalar:
        return opacity, color
    if opacity is not None and len(opacity) > TF_DIRECT_MAX_POINTS:
        opacity = tabulate(tuple(x for x, _ in tf.opacity), opacity)
        dr.make_opaque(opacity)  # a kernel input, not code
    if color is not None and len(color) > TF_DIRECT_MAX_POINTS:
        color = tabulate(tuple(row[0] for row in tf.color), color)
        dr.make_opaque(color)
    return opacity, color


def model(integrator) -> Model:
    """What the trace's transfer function is (classification.Model), fixed at load."""
    # a gradient whose normalized data change by less than ZERO_GRADIENT per unit step
    # has no direction
    min_gradient = shading.ZERO_GRADIENT * integrator.max_value / integrator.unit_step
    tf = integrator._tf
    domain = None
    if integrator._preintegrated and not tf.empty:
        low, high = integrator._plan.table.domain
        domain = (low, 1.0 / (high - low))
    it = integrator
    if it.dynamic:  # tables over the data's range (dynamic_constants), whatever the TF
        domain_x = it._data_range
        return Model(it._shaded, it.gradient, it.gradient_step, it.shininess, it.two_sided,
                     it._dynamic_min_gradient**2, domain_x, domain_x, None)
    return Model(it._shaded, it.gradient, it.gradient_step, it.shininess, it.two_sided,
                 min_gradient**2,
                 None if tf.opacity is None else tuple(x for x, _ in tf.opacity),
                 None if tf.color is None else tuple(row[0] for row in tf.color), domain)


def traversable(integrator) -> dict:
    """Traversable copies of the transfer-function parameters and control values (JIT
    variants; scalar ones: none): the primal kernel bakes the Python floats in, the
    differential passes read these."""
    it, tf = integrator, integrator._tf
    if it.grid.scalar:
        return {}
    out = {name: mi.Color3f(*it.base_color) if name == "base_color"
           else mi.Float(getattr(it, name)) for name in parameters.DIFFERENTIABLE}
    if tf.opacity is not None:
        out["opacity_values"] = mi.Float([a for _, a in tf.opacity])
    if tf.color is not None:
        out["color_values"] = mi.Float([c for row in tf.color for c in row[1:]])
    return out


def opaque(value):
    """A value as a kernel input, not a literal of the trace."""
    value = type(value)(value)
    dr.make_opaque(value)
    return value


def dynamic_constants(integrator) -> Constants:
    """``dynamic``: every constant a kernel input, the transfer function's opacity and colour
    as tables of TF_TABLE_SIZE entries over the data's range (numpy's float64 evaluation of
    the function, Eq 7 included): a new function or window is new table values, the same
    kernel."""
    it = integrator
    a, rgb = dynamic_tables(it)
    return Constants(opaque(mi.Float(1.0 / it.max_value)), opaque(mi.Float(it.ambient)),
                     opaque(mi.Float(it.diffuse)), opaque(mi.Float(it.specular)),
                     opaque(mi.Color3f(*it.base_color)), mi.Float(a),
                     mi.Float(np.ascontiguousarray(rgb, np.float32).ravel()))


def dynamic_tables(integrator) -> tuple[np.ndarray, np.ndarray]:
    """``dynamic``: the opacity table (float32, as the kernel reads it) and the colour
    table of TF_TABLE_SIZE entries over the data's range."""
    low, high = integrator._data_range
    xs = np.linspace(low, high, TF_TABLE_SIZE)
    a, rgb = transfer.evaluate(integrator._tf, xs, integrator.max_value)
    return np.clip(a, 0.0, 1.0).astype(np.float32), rgb


def build_transfer_function(integrator) -> transfer.TransferFunction:
    """The integrator's transfer function from its properties (the data's histogram only
    where a preset's window comes from it)."""
    it = integrator
    window = (it.window_low, it.window_high)
    values, counts = (it.grid.histogram() if transfer.needs_histogram(it.transfer_function,
                                                                      window) else (None, None))
    return transfer.from_properties(it.opacity_points, it.color_points, it.transfer_function,
                                    values, window, counts)


def set_transfer(integrator, opacity_points, color_points, transfer_function, window_low,
                 window_high, max_value) -> None:
    """:meth:`OpacorrIntegrator.set_transfer`'s values: the properties checked by the table,
    the transfer function rebuilt, the traversed copies following it."""
    values = {"opacity_points": opacity_points or "", "color_points": color_points or "",
              "transfer_function": transfer_function or "", "window_low": window_low,
              "window_high": window_high}
    for name, value in values.items():
        if value not in ("", None):
            value = parameters.BY_NAME[name].check(name, value)
        setattr(integrator, name, value)
    if max_value is not None:
        integrator.max_value = parameters.BY_NAME["max_value"].check("max_value", max_value)
    integrator._tf = build_transfer_function(integrator)
    if not integrator.dynamic:
        integrator._parameters = traversable(integrator)


def dynamic_set_up(integrator) -> None:
    """``dynamic``: the data's range (the tables' domain) and the zero-gradient test at the
    load's ``max_value`` (fixed at trace time)."""
    it = integrator
    if it._preintegrated:
        raise ValueError("opacorr: dynamic = true reads the transfer function from a table; "
                         "use a correction other than 'preintegrated'")
    lo, hi = it.grid.macro_ranges()
    low, high = float(np.min(lo)), float(np.max(hi))
    it._data_range = (low, high if high > low else low + 1.0)
    it._dynamic_min_gradient = shading.ZERO_GRADIENT * it.max_value / it.unit_step
