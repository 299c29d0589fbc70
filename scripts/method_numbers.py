"""The small costs and differences docs/method.md quotes, measured on today's code.

- ``preintegration_table``: building the pre-integration table (``preintegration.table``, an
  R x R grid of float64 Gauss-Legendre integrals) at R = 256, 1024, 2048: medians of 5.
- ``literal_recompile``: ``max_value`` is a literal in the primal kernel, so a render after
  writing a new value through ``mi.traverse`` compiles its march again. The default scene
  (Marschner-Lobb 64^3, 64^2, ``newman`` at N = 5): from Dr.Jit's kernel history, the compile
  time (code generation and LLVM) of a render after each of 5 new values, against a render
  with the value unchanged (its kernels come from the cache). The new values are drawn from
  the system's entropy so that an earlier run's disk cache does not hold their kernels.
- ``gradient_schemes``: the mean difference of the two gradient schemes (``grid``, ``sample``)
  relative to the image mean, shaded, lacroute N = 2, the default scene at 48^2 lit by one
  directional light (what ``tests/test_shading.py`` bounds).

Outputs: figures/method_numbers.{csv,json}.

Usage: python scripts/method_numbers.py [--repeats 5]
"""

from __future__ import annotations

import statistics
import time

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import harness, preintegration
from mi_opacorr.scenes import default_scene

NAME = "method_numbers"
TABLE_RESOLUTIONS = (256, 1024, 2048)
RECOMPILE_RESOLUTION = 64
SCHEMES_RESOLUTION = 48  # tests/test_shading.py: test_schemes_agree_on_smooth_data
#: The light of tests/test_shading.py's scenes: the direction its light travels.
LIGHT_TRAVEL = [0.3, -0.5, -1.0]


#: Every row has every column (one CSV for the three parts); a part leaves the others empty.
COLUMNS = ("seconds", "kernels_compiled", "relative_difference")


def row(part: str, case: str, **values) -> dict:
    return {"part": part, "case": case, **{c: values.get(c, "") for c in COLUMNS}}


def table_rows(repeats: int) -> list[dict]:
    """The pre-integration table's build time at each resolution (median seconds)."""
    rows = []
    for resolution in TABLE_RESOLUTIONS:
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            preintegration.table(1.0, resolution)
            times.append(time.perf_counter() - started)
        rows.append(row("preintegration_table", f"R = {resolution}",
                        seconds=round(statistics.median(times), 4)))
    return rows


def compile_seconds(scene) -> tuple[float, int]:
    """(compile seconds, kernels not from the cache) of one render of ``scene``."""
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history()
        dr.eval(mi.render(scene))
        history = dr.kernel_history()
    compiled = [k for k in history if not k.get("cache_hit", False)]
    milliseconds = sum(k.get("codegen_time", 0.0) + k.get("backend_time", 0.0) for k in compiled)
    return milliseconds / 1e3, len(compiled)


def recompile_rows(repeats: int) -> list[dict]:
    """The compile time of a render after a new ``max_value`` against one after none."""
    scene = mi.load_dict(default_scene(resolution=RECOMPILE_RESOLUTION, correction="newman",
                                       oversampling=5))
    params = mi.traverse(scene)
    compile_seconds(scene)  # the first render: whatever it compiles is not counted
    unchanged, changed, kernels = [], [], []
    rng = np.random.default_rng()  # fresh values each run: no kernel of an earlier run fits
    for _ in range(repeats):
        unchanged.append(compile_seconds(scene)[0])
        params["integrator.max_value"] = mi.Float(float(rng.uniform(200.0, 300.0)))
        params.update()
        seconds, count = compile_seconds(scene)
        changed.append(seconds)
        kernels.append(count)
    return [row("literal_recompile", "unchanged", seconds=round(statistics.median(unchanged), 4),
                kernels_compiled=0),
            row("literal_recompile", "new max_value", seconds=round(statistics.median(changed), 4),
                kernels_compiled=max(kernels))]


def schemes_row() -> dict:
    """The two gradient schemes' mean image difference over the image mean."""
    images = {}
    for scheme in ("grid", "sample"):
        scene = default_scene(resolution=SCHEMES_RESOLUTION, correction="lacroute",
                              oversampling=2, transfer="shaded", gradient=scheme)
        scene["light"] = {"type": "directional", "direction": LIGHT_TRAVEL,
                          "irradiance": {"type": "rgb", "value": 1.0}}
        images[scheme] = np.asarray(mi.render(mi.load_dict(scene)))[..., :3]
    difference = np.abs(images["grid"] - images["sample"]).mean() / images["grid"].mean()
    return row("gradient_schemes", "grid against sample",
               relative_difference=float(f"{difference:.3g}"))


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--repeats", type=int,
                                                                default=5))
    rows = table_rows(run.args.repeats) + recompile_rows(run.args.repeats) + [schemes_row()]
    for measured in rows:
        print(measured)
    run.finish(rows, table_resolutions=list(TABLE_RESOLUTIONS),
               recompile_resolution=RECOMPILE_RESOLUTION)


if __name__ == "__main__":
    main()
