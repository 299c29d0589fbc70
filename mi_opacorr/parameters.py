"""The ``opacorr`` integrator's parameters: one table, from which everything else is derived.

Each :class:`Parameter` holds its name, type, default, validation, documentation, whether
``mi.traverse`` exposes it as differentiable and whether scene files and the command line
may set it (``<default name=...>`` / ``-D name=value``). The integrator reads its properties
through :func:`read`, its docstring's parameter table is :func:`rst_table`, the one of
docs/parameters.md (through :mod:`mi_opacorr.docgen`) is :func:`markdown_table`, and the
default scene and the CLI take their keys from :data:`SCENE_KEYS`. Nothing here imports
Mitsuba: the table can be read without a variant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from . import preintegration, shading, transfer
from .corrections import CORRECTIONS, correction_names
from .lookup import DEFAULT_LOOKUP_MEMORY_GIB

#: Not a per-voxel correction: each segment between consecutive samples is integrated exactly
#: for linearly varying data, from a table (:mod:`mi_opacorr.preintegration`).
PREINTEGRATED = "preintegrated"

#: Every built-in value of ``correction``.
MODES = (*CORRECTIONS, PREINTEGRATED)

#: Lighting models of the transfer function (paper Eq. 7 and Eq. 8).
TRANSFERS = ("gray", "shaded")
#: The primal render's ray orders (the first is the default): mi_opacorr.wavefront.tile_order,
#: or Mitsuba's row order.
RAY_ORDERS = ("tiles", "rows")
#: How the volume meets a scene with shapes (the first is the default): mi_opacorr.light_paths,
#: or mi_opacorr.surfaces' composite.
SCENE_LIGHTS = ("paths", "composite")
#: How the shaded transfer function's samples see their delta lights through the volume (the
#: first is the default): unshadowed, a march toward each light, a light volume
#: (mi_opacorr.self_shadows).
SELF_SHADOWS = ("off", "exact", "light_volume")

#: ``read_strategy``'s values: ``auto`` and :data:`mi_opacorr.read_strategies.STRATEGIES`
#: names (tests/test_read_strategies.py checks they agree).
READ_STRATEGIES = ("auto", "values", "float_table", "face_words", "gradient_words", "words")

#: Default correction mode: the paper's method (irrelevant at the default oversampling of 1).
DEFAULT_CORRECTION = "newman"

#: Default accumulated opacity at which a ray stops (early ray termination).
DEFAULT_TERMINATION_THRESHOLD = 0.99

#: Default position of the unit sample in its unit step: voxel centres for axis-aligned rays.
DEFAULT_SAMPLE_OFFSET = 0.5

#: Prefix of every message about a bad property (the plugin's name).
PREFIX = "opacorr: parameter"


class Derived:
    """A default computed from the volume at load time (``unit_step``, ``max_value``)."""

    def __init__(self, text: str) -> None:
        self.text = text

    def __repr__(self) -> str:
        return self.text


@dataclass(frozen=True)
class Parameter:
    """One integrator property."""

    name: str
    kind: str  # Mitsuba's doc type: string, integer, float, boolean, rgb
    default: object  # a value, or a Derived default the integrator computes
    check: Callable[[str, object], object]  # validates, returns the normalized value
    doc: str
    differentiable: bool = False
    scene_key: bool = True  # settable by <default>/-D
    summary: str = ""  # one line for the table in docs/parameters.md


# --------------------------------------------------------------------------- validators


def _is_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float)


def one_of(allowed: Callable[[], Sequence[str]]) -> Callable[[str, object], str]:
    """A string from ``allowed()`` (called at load time, so registered names count)."""

    def check(name: str, value) -> str:
        names = tuple(allowed())
        if value not in names:
            raise ValueError(f"opacorr: unknown {name} {value!r}; allowed values: "
                             + ", ".join(names))
        return value

    return check


def integer_at_least(low: int, what: str) -> Callable[[str, object], int]:
    def check(name: str, value) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{PREFIX} {name!r} must be an integer >= {low} ({what}), got "
                             f"{value!r}")
        return value

    return check


def positive(what: str, role: str = "", unit: str = "") -> Callable[[str, object], float]:
    """A finite number > 0: "must be {what} > 0{unit}"; ``role`` (if any) follows the name."""
    label = f" ({role})" if role else ""

    def check(name: str, value) -> float:
        if not _is_number(value) or not 0.0 < value < math.inf:
            raise ValueError(f"{PREFIX} {name!r}{label} must be {what} > 0{unit}, got "
                             f"{value!r}")
        return float(value)

    return check


def non_negative(name: str, value) -> float:
    if not _is_number(value) or not 0.0 <= value < math.inf:
        raise ValueError(f"{PREFIX} {name!r} must be a finite number >= 0, got {value!r}")
    return float(value)


def in_interval(low: float, high: float, closed_low: bool, closed_high: bool,
                why: str) -> Callable[[str, object], float]:
    brackets = ("[" if closed_low else "(") + f"{low:g}, {high:g}" + ("]" if closed_high else ")")

    def check(name: str, value) -> float:
        ok = _is_number(value) and (low <= value if closed_low else low < value) and (
            value <= high if closed_high else value < high)
        if not ok:
            raise ValueError(f"{PREFIX} {name!r} must lie in {brackets} ({why}), got {value!r}")
        return float(value)

    return check


def optional_number(name: str, value) -> float | None:
    """A finite number, or None (the default is then derived where it is used)."""
    if value is None:
        return None
    if not _is_number(value) or not math.isfinite(value):
        raise ValueError(f"{PREFIX} {name!r} must be a finite number (data units), got "
                         f"{value!r}")
    return float(value)


def points(stride: int) -> Callable[[str, object], str]:
    """Transfer-function control points as a string (validated: see mi_opacorr.transfer)."""

    def check(name: str, value) -> str:
        if not isinstance(value, str):
            raise ValueError(f"{PREFIX} {name!r} must be a string of numbers, got {value!r}")
        transfer.parse_points(name, value, stride)
        return value

    return check


def transfer_source(name: str, value) -> str:
    """A preset name or the path of a ParaView JSON file ("" for none)."""
    if not isinstance(value, str):
        raise ValueError(f"{PREFIX} {name!r} must be a preset name or a file path, got "
                         f"{value!r}")
    if value and value not in transfer.PRESETS and not Path(value).suffix.lower() == ".json":
        raise ValueError(f"opacorr: unknown transfer function preset {value!r}; presets: "
                         + ", ".join(transfer.PRESETS) + " (or the path of a ParaView .json "
                         "file)")
    return value


def boolean(name: str, value) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{PREFIX} {name!r} must be a boolean, got {value!r}")
    return value


def rgb(name: str, value) -> tuple[float, float, float]:
    """``<rgb>``, 3 numbers (a sequence, or a string ``"r, g, b"``) or one number (gray)."""
    try:
        if isinstance(value, str):
            values = [float(c) for c in value.replace(",", " ").split()]
            values = values * 3 if len(values) == 1 else values
        elif _is_number(value):
            values = [float(value)] * 3
        else:
            values = [float(c) for c in value]
    except (TypeError, ValueError):
        values = []
    if isinstance(value, bool) or len(values) != 3 or not all(0.0 <= c < math.inf
                                                              for c in values):
        raise ValueError(f"{PREFIX} {name!r} must be an RGB colour (<rgb>, 3 numbers or one, "
                         f"or \"r, g, b\") with finite components >= 0, got {value!r}")
    return tuple(values)


# --------------------------------------------------------------------------- the table

PARAMETERS: tuple[Parameter, ...] = (
    Parameter(
        "correction", "string", DEFAULT_CORRECTION,
        one_of(lambda: (*correction_names(), PREINTEGRATED)),
        "Opacity correction of the oversampled samples: ``none`` (raw per-voxel opacity "
        "``a``), ``lacroute`` (``a' = 1 - (1 - a)^(1/N)`` per sample; on the LLVM backend by "
        "short polynomials for ``log2`` and ``exp2 - 1``, a few ulps), ``newman`` (Lee & "
        "Newman: all N samples of a voxel scaled by one ``p`` from the quadratic fit of "
        "``F(p) = prod_i (1 - p a_i) - (1 - a_1)``), ``exact`` (the same with the exact root "
        "of ``F``: 9 safeguarded Newton steps, ``|p - p*| <= 1e-6`` in float32 for N <= 64) "
        "or ``geometric`` (one ``p`` per voxel as in ``newman``, but for Lacroute's voxel "
        "transparency ``(prod_i (1 - a_i))^(1/N)``, so it converges as N grows on "
        "Marschner-Lobb, not on dense CT; ceil(N/4) log, two exp and 1 Newton step per voxel, "
        "the last sample fixes the transparency exactly), or ``preintegrated`` (no per-voxel "
        "correction: every segment between consecutive samples, of length ``unit_step / N``, "
        "is integrated exactly for data varying linearly along it, looked up bilinearly in a "
        "table built at load; the segments run from sample to sample on the grid of the other "
        "modes, ``sample_offset`` included, so at N = 1 and offset 0.5 axis rays integrate "
        "voxel centre to voxel centre; gray and shaded), or a name registered with "
        "``mi_opacorr.register_correction`` before the scene is loaded.",
        summary=(
        '`none`, `lacroute`, `newman`, `exact`, `geometric`, `preintegrated`, or a '
        'registered name')),
    Parameter(
        "oversampling", "integer", 1, integer_at_least(1, "samples per unit step"),
        "Samples per unit step, ``N >= 1``. The first of the N samples is the unit sample. "
        "With ``N = 1`` every correction gives the plain unit-sampled render.",
        summary='N ≥ 1 samples per unit step; the first is the unit sample'),
    Parameter(
        "unit_step", "float", Derived("the smallest voxel spacing of the volume"),
        positive("a finite length", unit=" in world units"),
        "Length of one unit step (one voxel) in world units; opacities are defined per unit "
        "step.",
        summary='unit step (one voxel) in world units; opacities are per unit step'),
    Parameter(
        "sample_offset", "float", DEFAULT_SAMPLE_OFFSET,
        in_interval(0.0, 1.0, True, False, "fraction of the unit step"),
        "Position of the unit sample inside its unit step, as a fraction in [0, 1): unit "
        "sample ``k`` lies at ``t_enter + (k + sample_offset) unit_step``. 0.5 puts the unit "
        "samples of axis-aligned rays on voxel centres; with 0 the N samples of each unit step "
        "tile the box exactly, so ``lacroute`` converges to the continuous integral as N grows "
        "(with 0.5 its limit is that integral shifted by half a step).",
        summary=(
        'unit sample k at `t_enter + (k + offset) unit_step`; 0.5: voxel centres, 0: the '
        'N samples tile each step')),
    Parameter(
        "max_value", "float", Derived("the maximum of the grid, or 1 for an all-zero grid"),
        positive("a finite value"),
        "Data value ``M`` that maps to full opacity and intensity.", differentiable=True,
        summary='data value M of full opacity'),
    Parameter(
        "transfer", "string", TRANSFERS[0], one_of(lambda: TRANSFERS),
        "Transfer function: ``gray`` (paper Eq. 7: ``C = a = clip(D / M, 0, 1)``) or "
        "``shaded`` (paper Eq. 8: opacity ``a = clip(D / M, 0, 1)``, colour from Blinn–Phong "
        "reflection with the data gradient as the normal, lit by the scene's emitters; see "
        "below).",
        summary=(
        '`gray`: `C = a = clip(D/M, 0, 1)` (paper Eq. 7); `shaded`: same opacity, '
        "Blinn–Phong colour lit by the scene's emitters (Eq. 8)")),
    Parameter(
        "opacity_points", "string", "", points(2),
        "Piecewise-linear opacity transfer function: ``\"v0 a0 v1 a1 ...\"``, data values "
        "ascending in the data's own units, opacity per unit step in [0, 1], constant beyond "
        "the end points. Empty: Eq 7's ``clip(D / M, 0, 1)``. Its values are traversed as "
        "``opacity_values`` (differentiable).",
        summary="`\"v0 a0 v1 a1 ...\"`: opacity per unit step over the data value"),
    Parameter(
        "color_points", "string", "", points(4),
        "Piecewise-linear colour transfer function: ``\"v0 r0 g0 b0 v1 ...\"``, linear RGB "
        "in [0, 1]: the emitted colour (gray) or the Blinn–Phong base colour (shaded). Empty: "
        "Eq 7's gray ``clip(D / M, 0, 1)``. Traversed as ``color_values``.",
        summary="`\"v0 r0 g0 b0 v1 ...\"`: linear RGB over the data value"),
    Parameter(
        "transfer_function", "string", "", transfer_source,
        "A preset (``ramp`` = Eq 7, ``window``, ``bone``, ``soft_tissue``; see "
        "``mi_opacorr.transfer``) or the path of a ParaView colour-map JSON file; "
        "``opacity_points``/``color_points`` override its opacity/colour.",
        summary="preset (`ramp`, `window`, `bone`, `soft_tissue`) or ParaView `.json`"),
    Parameter(
        "window_low", "float", Derived("Otsu's threshold of the data, between air and object"),
        optional_number, "Lower end of the presets' window, in data units.",
        summary="presets' window start (data units)"),
    Parameter(
        "window_high", "float", Derived("the 99.5th percentile of the data"),
        optional_number, "Upper end of the presets' window, in data units.",
        summary="presets' window end (data units)"),
    Parameter(
        "gradient", "string", shading.DEFAULT_GRADIENT, one_of(lambda: shading.GRADIENT_SCHEMES),
        "Gradient of the ``shaded`` transfer function: ``grid`` (the paper's scheme 1: central "
        "differences at the 8 surrounding grid points, trilinearly interpolated; precomputed "
        "at load) or ``sample`` (scheme 2: central differences of the interpolated field at "
        "the sample point, 6 extra lookups).",
        summary='shaded only: `grid` (paper scheme 1) or `sample` (scheme 2)'),
    Parameter(
        "gradient_step", "float", shading.DEFAULT_GRADIENT_STEP,
        positive("a finite number", "a step in voxels"),
        "Step of the ``sample`` scheme's central differences, in voxels (> 0). With 1 the two "
        "schemes are the same function inside the volume (trilinear interpolation commutes "
        "with differencing); they differ in the outer voxel layer.",
        summary='step of the `sample` scheme in voxels'),
    Parameter(
        "self_shadows", "string", SELF_SHADOWS[0], one_of(lambda: SELF_SHADOWS),
        "Whether the shaded transfer function's samples are lit through the volume (``transfer "
        "= shaded``). ``off``: every delta light reaches every sample unattenuated. "
        "``exact``: each sample marches toward each delta light (steps of ``shadow_step`` unit "
        "steps, Lacroute's correction to that length, the sample's own step left out) and "
        "multiplies the light's irradiance by that transmittance. ``light_volume``: per "
        "directional light a transmittance grid at half the volume's resolution (each of its "
        "points marched toward the light once, as ``exact``), looked up trilinearly at each "
        "sample; rebuilt when the light, the transfer function or the data change; point and "
        "spot lights take ``exact``.",
        summary="`off`, `exact` (march to each light) or `light_volume` (a grid per sun)"),
    Parameter(
        "shadow_step", "float", 1.0, positive("a finite number", "a step in unit steps"),
        "Step of the self-shadow marches in unit steps (> 0): larger is faster and coarser.",
        summary="step of the self-shadow marches, in unit steps"),
    Parameter(
        "lookup_memory", "float", DEFAULT_LOOKUP_MEMORY_GIB, non_negative,
        "GiB the integrator may spend on lossless lookup tables of an 8-bit ``opacorr_grid`` "
        "(faster; the same image bit for bit, but for gray rays exactly along x, where the "
        "face shift interpolates y and z first: within float rounding): shaded with the "
        "``grid`` scheme, first its "
        "central differences (4 bytes a voxel: 9 bits an axis; 16 reads a sample instead of "
        "32), then the face words (4 bytes a voxel: the 4 values of a cell face in one 32-bit "
        "word; a trilinear lookup reads 2 instead of 8, along x 1); gray renders the face "
        "words alone. What does "
        "not fit is read from the packed values; 0 always does. Other grids: none (16-bit "
        "grids read their values, float32 gridvolumes keep their 16-byte gradient table).",
        summary='8-bit packed grids: GiB for lossless lookup tables (gradients, corners)'),
    Parameter(
        "read_strategy", "string", READ_STRATEGIES[0], one_of(lambda: READ_STRATEGIES),
        "How the render reads the grid (every way gives the same image; they differ in speed "
        "and memory, and which is fastest depends on the CPU and the volume's size). "
        "``auto``: at the first render of a grid of at least 128^3 voxels on a JIT variant, "
        "each applicable way times a short calibration march of the render's own kernel on "
        "this machine and the fastest is kept, remembered per CPU, data type, size class, "
        "transfer, N and share of empty cells (to a tenth) in "
        "``~/.cache/mi-opacorr/read_plans.json`` (``MI_OPACORR_CACHE_DIR`` moves it), so the "
        "next load measures nothing (a transfer function changed during an optimisation "
        "measures again where it moves that share to another tenth: force a way to avoid "
        "that); elsewhere the first that applies of "
        "``float_table``, ``face_words``, ``gradient_words``, ``words``. ``values``: a "
        "gridvolume's float32 array; ``words``: a packed grid's words alone; "
        "``gradient_words``: + 8-bit differences (shaded ``grid`` scheme); ``face_words``: + "
        "the cell faces' words (with the gradient words where shaded); ``float_table``: a "
        "packed grid's shaded lookups through a float32 table, in cache. A forced way that "
        "cannot serve the volume within ``lookup_memory`` is refused in one line.",
        summary="`auto` (measured on this machine, cached) or a way to read the grid"),
    Parameter("ambient", "float", shading.DEFAULT_AMBIENT, non_negative,
              "Blinn–Phong ambient coefficient ``k_a >= 0``.", differentiable=True,
        summary='Blinn–Phong ambient coefficient ≥ 0'),
    Parameter("diffuse", "float", shading.DEFAULT_DIFFUSE, non_negative,
              "Diffuse coefficient ``k_d >= 0``.", differentiable=True,
        summary='diffuse coefficient ≥ 0'),
    Parameter("specular", "float", shading.DEFAULT_SPECULAR, non_negative,
              "Specular coefficient ``k_s >= 0``.", differentiable=True,
        summary='specular coefficient ≥ 0'),
    Parameter("shininess", "float", shading.DEFAULT_SHININESS,
              positive("a finite number", "the specular exponent"), "Specular exponent (> 0).",
        summary='specular exponent > 0'),
    Parameter("base_color", "rgb", (1.0, 1.0, 1.0), rgb,
              "Colour multiplying the ambient and diffuse terms (an ``<rgb>`` or one number).",
              differentiable=True,
        summary='colour of the ambient and diffuse terms (rgb, one number or `"r, g, b"`)'),
    Parameter(
        "two_sided", "boolean", True, boolean,
        "Light both sides of a gradient (``|n . l|``), as volume renderers usually do: a "
        "gradient's sign depends on which side of a feature a sample lies.",
        summary='light both sides of a gradient (`\\|n·l\\|`)'),
    Parameter(
        "preintegration_resolution", "integer", preintegration.DEFAULT_RESOLUTION,
        integer_at_least(2, "table entries per axis"),
        "Entries per axis of the ``preintegrated`` table (front value x back value), on a "
        "grid warped towards full opacity; 256 keeps its error below 1e-4.",
        summary='`preintegrated` only: table entries per axis (≥ 2)'),
    Parameter(
        "jitter", "boolean", False, boolean,
        "Jittered ray starts: each ray's unit samples sit at ``t_enter + (k + xi) unit_step`` "
        "for every ``k`` that keeps them inside the box, ``xi`` in [0, 1) drawn from the "
        "sampler (replacing ``sample_offset``), so that several samples per pixel average out "
        "wood-grain banding (an unbiased estimate of the box integral per unit step). With "
        "the example scenes' non-jittered stratified sampler the K draws of a pixel are the K "
        "stratum midpoints (at 1 spp: 1/2).",
        summary=(
        'jittered ray starts: unit sample k at `t_enter + (k + ξ) unit_step`, ξ from the '
        'sampler per ray (replaces `sample_offset`)')),
    Parameter(
        "empty_space_skipping", "boolean", True, boolean,
        "Lossless empty-space skipping in the primal render: the ray steps over whole unit "
        "steps whose samples all lie in a macro cell of 4^3 voxels (plus a 1-voxel apron) "
        "where the transfer function's opacity is 0 for the cell's whole value range, so "
        "every sample that is taken sits where it sits without skipping (the same image). "
        "Rebuilt when the data or the transfer function change; off by itself where fewer "
        "than 30 % / N of the cells (at least 5 %) are empty, where its per-step lookup "
        "costs more than it saves, for ``preintegrated`` and registered corrections; "
        "the differential passes march plainly.",
        summary="step over empty 4^3 macro cells (lossless; auto-off where it cannot pay)"),
    Parameter(
        "ray_order", "string", RAY_ORDERS[0], one_of(lambda: RAY_ORDERS),
        "Order in which the primal render marches the camera rays. ``tiles``: packets of "
        "4 x 4 pixels inside 32 x 32-pixel tiles, so that the rays of one SIMD packet read "
        "neighbouring voxels along every view (measured faster out of cache, most along "
        "oblique views: scripts/bench_user_path.py ``--rows``); each pixel keeps the rays "
        "and random numbers of Mitsuba's order: the same image (bit for bit with a box "
        "filter; a wider filter adds the samples into a pixel in another order). ``rows``: "
        "Mitsuba's own render (row order). ``tiles`` applies to the volume alone on LLVM "
        "variants, with neither ``samples_per_pass`` nor ``timeout``; elsewhere Mitsuba's "
        "order is used.",
        summary="primal ray order: `tiles` (4x4-pixel packets, the same image) or `rows`"),
    Parameter(
        "dynamic", "boolean", False, boolean,
        "The transfer function, its window, ``max_value`` and the shading constants as kernel "
        "inputs instead of constants baked into the trace, so that changing them "
        "(:meth:`~mi_opacorr.integrator.OpacorrIntegrator.set_transfer`, or through "
        "``mi.traverse``) compiles nothing new: what ``mi-opacorr view`` renders with. The "
        "transfer function is then read from a table of 4096 entries over the data's range "
        "(opacity and colour: RGB samples even for gray data), empty-space skipping is off "
        "and ``preintegrated`` is refused.",
        summary="TF, window and shading as kernel inputs (the viewer: no recompiling)"),
    Parameter(
        "scene_light", "string", SCENE_LIGHTS[0], one_of(lambda: SCENE_LIGHTS),
        "How the volume meets a scene with shapes. ``paths``: opacorr traces the light paths "
        "of a nested ``path`` or ``prb`` integrator itself (its ``max_depth`` and "
        "``rr_depth``; BSDF and emitter sampling with MIS), marching every path segment "
        "through the volume and every shadow ray's transmittance: the volume casts shadows "
        "on the surfaces from every emitter and is seen in mirrors and through glass. "
        "``composite``: the nested integrator renders the surfaces alone and the volume is "
        "composited in front, ``L = L_volume + T L_nested`` (no shadows, no reflections; "
        "what other nested integrators, e.g. ``direct`` or ``aov``, always get). A scene "
        "without shapes traces the volume alone either way.",
        summary="`paths` (shadows, mirrors: opacorr traces the light paths) or `composite`"),
    Parameter(
        "termination_threshold", "float", DEFAULT_TERMINATION_THRESHOLD,
        in_interval(0.0, 1.0, False, True, "1 disables early ray termination"),
        "Early ray termination: a ray stops after the voxel at which its accumulated opacity "
        "reaches this value; 1 disables it.",
        summary='stop a ray once its accumulated opacity reaches this; 1 disables'),
)

BY_NAME = {p.name: p for p in PARAMETERS}

#: What scene files may declare as ``<default>`` and ``-D`` may set, in table order.
SCENE_KEYS = tuple(p.name for p in PARAMETERS if p.scene_key)

#: Parameters ``mi.traverse`` exposes as differentiable, in table order.
DIFFERENTIABLE = tuple(p.name for p in PARAMETERS if p.differentiable)


def read(get: Callable[[str, object], object], derived: dict[str, Callable[[], object]]
         ) -> dict[str, object]:
    """Every parameter's validated value: ``get(name, default)`` reads a property (e.g.
    ``props.get``); ``derived[name]()`` computes a :class:`Derived` default (called only when
    the property is absent)."""
    values = {}
    for p in PARAMETERS:
        if isinstance(p.default, Derived):
            value = get(p.name, None)
            value = derived[p.name]() if value is None else value
        else:
            value = get(p.name, p.default)
        values[p.name] = p.check(p.name, value)
    return values


def format_default(p: Parameter, style: str = "rst") -> str:
    """The default as the docs print it: ``gray`` as a literal, 0.99 as ``0.99``."""
    value = p.default
    if isinstance(value, Derived):
        return value.text
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        if not value:
            return "empty"
        return f"``{value}``" if style == "rst" else f"`{value}`"
    if isinstance(value, tuple):
        return "1, white" if value == (1.0, 1.0, 1.0) else ", ".join(f"{v:g}" for v in value)
    return f"{value:g}"


_RST_TYPES = {"string": "|string|", "integer": "|int|", "float": "|float|",
              "boolean": "|bool|", "rgb": "|rgb| or |float|"}


def rst_table(indent: str = "    ") -> str:
    """The ``.. pluginparameters::`` block of the integrator's docstring (``volume`` first)."""
    rows = [("volume", "|volume|",
             "The grid to render, named ``volume``: a nested ``gridvolume`` (float32, "
             "differentiable) or an ``opacorr_grid`` texture (the data in its own type: "
             "``load_volume(path).plugin_dict()`` or a ``filename``), one channel of data "
             "values as stored (e.g. 0..255 for 8-bit CT), placed in the world by its "
             "``to_world`` (or the file's placement). Required.")]
    rows += [(p.name, _RST_TYPES[p.kind], f"{p.doc} (Default: {format_default(p)})")
             for p in PARAMETERS]
    lines = [f"{indent}.. pluginparameters::", ""]
    for name, kind, doc in rows:
        lines += [f"{indent} * - {name}", f"{indent}   - {kind}"]
        lines += _wrap(doc, f"{indent}   - ", f"{indent}     ")
        lines.append("")
    return "\n".join(lines)


def markdown_table() -> str:
    """The parameter table of docs/parameters.md: name, type, default, meaning, AD."""
    lines = ["| name | type | default | meaning | AD |", "|---|---|---|---|---|",
             "| `volume` | gridvolume or opacorr_grid | required | one-channel grid, values "
             "as stored, placed by its `to_world` (opacorr_grid: the data in its own type, "
             "not differentiable) | gridvolume |"]
    for p in PARAMETERS:
        lines.append(f"| `{p.name}` | {p.kind} | {format_default(p, 'md')} | {p.summary} | "
                     f"{'yes' if p.differentiable else ''} |")
    return "\n".join(lines)


def _wrap(text: str, first: str, rest: str, width: int = 92) -> list[str]:
    lines, line = [], first
    for word in text.split():
        if len(line) + len(word) + 1 > width and line.strip() not in ("", "-"):
            lines.append(line.rstrip())
            line = rest
        line += word + " "
    lines.append(line.rstrip())
    return lines


def convert(value: str) -> object:
    """A ``-D`` string as the typed value a Python-built scene takes (int, float, bool, str)."""
    for kind in (int, float):
        try:
            return kind(value)
        except ValueError:
            pass
    if value.lower() in ("true", "false"):
        return value.lower() == "true"
    return value


if __name__ == "__main__":  # python -m mi_opacorr.parameters: the markdown table
    print(markdown_table())


#: Parameters that matter only for the shaded transfer function (to_string leaves them out
#: of a gray integrator).
SHADING_ONLY = ("gradient", "gradient_step", "ambient", "diffuse", "specular", "shininess",
                "base_color", "two_sided")


def shown(integrator, name: str) -> bool:
    """Whether ``to_string`` shows parameter ``name``: shading parameters only when shaded,
    the transfer function's only where given, the table's size only when preintegrated."""
    if name in SHADING_ONLY:
        return integrator.transfer == "shaded"
    if name in ("opacity_points", "color_points", "transfer_function"):
        return bool(getattr(integrator, name))
    if name in ("window_low", "window_high"):
        return getattr(integrator, name) is not None
    return name != "preintegration_resolution" or integrator.correction == PREINTEGRATED


def describe(integrator) -> str:
    """The integrator's ``to_string``: the parameters that matter, its grid's resolution and
    the nested integrator."""
    fields = [f"{p.name} = {_show(getattr(integrator, p.name))}" for p in PARAMETERS
              if shown(integrator, p.name)]
    fields.append(f"resolution = {list(integrator.resolution)}")
    if integrator.nested is not None:
        fields.append("nested = " + str(integrator.nested).replace("\n", "\n  "))
    return "OpacorrIntegrator[\n" + "".join(f"  {f},\n" for f in fields) + "]"


def _show(value) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, float):
        return f"{value:g}"
    return str(list(value) if isinstance(value, tuple) else value)
