"""What a drag in ``mi-opacorr view`` costs: frame times and kernels compiled per step.

The engine CT (256^2 x 128 8-bit) through the viewer's own renderer
(:class:`mi_opacorr.viewer.renderer.Renderer`, ``dynamic`` integrators), lacroute N = 2,
gray and shaded: the first frame (tracing and compiling), then a sequence a user makes —
orbit steps (coarse frames, a quarter of the resolution at N = 1, then the full one), a new
opacity function, a preset, a window — each step's render time (median of ``--repeats``)
and the kernels compiled for it (Dr.Jit's kernel history: launches that missed the cache).

Outputs: figures/bench_viewer.{csv,json}.

Usage: python scripts/bench_viewer.py [--resolution 512] [--repeats 5]
"""

from __future__ import annotations

import statistics

import drjit as dr

from mi_opacorr import cpu, harness
from mi_opacorr.datasets import DATASETS, data_dir
from mi_opacorr.volume_io import load_volume

NAME = "bench_viewer"


def steps(transfer: str) -> list[tuple[str, dict, bool]]:
    base = {"correction": "lacroute", "oversampling": 2, "transfer": transfer}
    return [
        ("first frame", {"camera": {}, "params": {**base, "transfer_function": "window"}},
         False),
        ("orbit, coarse", {"camera": {"azimuth": 40, "elevation": 25},
                           "params": {**base, "transfer_function": "window"}}, True),
        ("orbit, full", {"camera": {"azimuth": 40, "elevation": 25},
                         "params": {**base, "transfer_function": "window"}}, False),
        ("new opacity points", {"camera": {"azimuth": 40, "elevation": 25},
                                "params": {**base, "opacity_points": "0 0 90 0.02 255 0.7"}},
         False),
        ("preset bone", {"camera": {"azimuth": 40, "elevation": 25},
                         "params": {**base, "transfer_function": "bone"}}, False),
        ("window drag", {"camera": {"azimuth": 40, "elevation": 25},
                         "params": {**base, "transfer_function": "window", "window_low": 60.0,
                                    "window_high": 200.0}}, False),
    ]


def configure(parser) -> None:
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--data-dir", default=None)


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    from mi_opacorr.viewer import state as view_state
    from mi_opacorr.viewer.renderer import Renderer
    entry = DATASETS["engine"]
    volume = load_volume(data_dir(run.args.data_dir) / entry.path, dims=entry.dims,
                         dtype=entry.dtype)
    renderer = Renderer(volume, (run.args.resolution,) * 2)
    rows = []
    for transfer in ("gray", "shaded"):
        for step, message, coarse in steps(transfer):
            state = view_state.state_from({"type": "state", **message})
            with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
                dr.kernel_history()
                _, first = renderer.frame(state, coarse)
                history = dr.kernel_history()
            compiled = sum(1 for k in history if "cache_hit" in k and not k["cache_hit"])
            times = [renderer.frame(state, coarse)[1] for _ in range(run.args.repeats)]
            rows.append({"transfer": transfer, "step": step, "coarse": coarse,
                         "first_ms": f"{1e3 * first:.1f}",
                         "ms": f"{1e3 * statistics.median(times):.1f}",
                         "kernels_compiled": compiled, "cpu": cpu.describe()})
            print(rows[-1], flush=True)
    run.finish(rows, resolution=run.args.resolution, repeats=run.args.repeats,
               volume="engine 256x256x128 uint8")


if __name__ == "__main__":
    main()
