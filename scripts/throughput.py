"""Ray-sample throughput, on the workload of a plain Dr.Jit marcher (the peer).

256^3 Marschner–Lobb grid (8-bit), 512^2 orthographic view along -z, N = 5 (sample distance
voxel/5), thin gray transfer function (opacity and colour x 0.02), early termination off so
every ray takes all its samples, for each correction mode. Samples per second
= rays x unit steps x N / median warm render time; every ray along -z crosses all 256 unit
steps, so the count is exact. PEERS.md measured VTK's CPU ray caster at ~88 M samples/s and a
plain Dr.Jit marcher at 92–103 M samples/s on this machine kind.

Outputs: figures/throughput.{csv,json}.

Usage: python scripts/throughput.py [--repeats 5]
"""

from __future__ import annotations

import mitsuba as mi

from mi_opacorr import harness
from mi_opacorr.corrections import CORRECTIONS
from mi_opacorr.scenes import default_scene
from mi_opacorr.timing import time_interleaved
from mi_opacorr.volumes import EIGHT_BIT_MAX

NAME = "throughput"
MODES = CORRECTIONS
GRID = 256
RESOLUTION = 512
OVERSAMPLING = 5
OPACITY_SCALE = 0.02
PEERS_SAMPLES_PER_S = {"vtk_fixed_point_cpu": 88e6, "plain_drjit_marcher": (92e6, 103e6)}


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: p.add_argument("--repeats", type=int,
                                                                default=5))
    args = run.args
    scenes = {m: mi.load_dict(default_scene(resolution=RESOLUTION, correction=m,
                                            oversampling=OVERSAMPLING, grid=GRID,
                                            max_value=EIGHT_BIT_MAX / OPACITY_SCALE,
                                            termination_threshold=1.0))
              for m in MODES}
    samples = RESOLUTION * RESOLUTION * GRID * OVERSAMPLING
    timings = time_interleaved(scenes, args.repeats)
    rows = []
    for m, t in timings.items():
        kernel = sorted(t["kernel"])[len(t["kernel"]) // 2]
        rows.append({"mode": m, "median_s": f"{t['median']:.4f}",
                     "kernel_median_s": f"{kernel:.4f}", "samples": samples,
                     "msamples_per_s": f"{samples / t['median'] / 1e6:.1f}",
                     "msamples_per_s_kernel": f"{samples / kernel / 1e6:.1f}"})
        print(rows[-1])
    run.finish(rows, grid=GRID, resolution=RESOLUTION, oversampling=OVERSAMPLING,
               opacity_scale=OPACITY_SCALE, peers=PEERS_SAMPLES_PER_S)


if __name__ == "__main__":
    main()
