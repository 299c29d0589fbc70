"""The float64 numpy twin of the ray caster, module for module: :mod:`.corrections`,
:mod:`.grid`, :mod:`.shading` and :mod:`.march` mirror the Dr.Jit modules of the same names
(:func:`.march.render_rays` is the whole integrator). It imports neither drjit nor mitsuba,
so tests compare the integrator against an independent implementation of the same
algorithm. The names below are re-exported so that tests can write ``twin.correct(...)``.
"""

from .corrections import (
    CORRECTION_FUNCTIONS,
    GEOMETRIC_ITERATIONS,
    correct,
    correct_exact,
    correct_geometric,
    correct_lacroute,
    correct_newman,
    correct_none,
    newman_residual,
    newman_scale,
    newman_scale_exact,
    quadratic_fit,
    quadratic_root_unit,
)
from .grid import (
    Grid,
    index_gradient_grid,
    index_gradient_sample,
    unit_box_interval,
    world_gradient,
)
from .march import DEFAULT_SAMPLE_OFFSET, composite, march, render_rays
from .shading import Shading, blinn_phong, lights_at, outward_normal

__all__ = [
    "CORRECTION_FUNCTIONS", "DEFAULT_SAMPLE_OFFSET", "GEOMETRIC_ITERATIONS", "Grid",
    "Shading", "blinn_phong", "composite", "correct", "correct_exact", "correct_geometric",
    "correct_lacroute", "correct_newman", "correct_none", "index_gradient_grid",
    "index_gradient_sample", "lights_at", "march", "newman_residual", "newman_scale",
    "newman_scale_exact", "outward_normal", "quadratic_fit", "quadratic_root_unit",
    "render_rays", "unit_box_interval", "world_gradient",
]
