"""How near the machine's limit a render runs: cycles per sample against the gather bound.

A trilinear sample reads 8 grid values. This script measures, on this machine, how fast
Dr.Jit's LLVM backend gathers: 8 float32 gathers a lane (each lane summing them, so nothing
is optimized away) from a table of 256 KiB (in L2), 16 MiB (in L3) and 1 GiB (memory), with
indices random or coherent (lanes of a packet reading neighbouring entries, as a packet of
neighbouring rays does), warm medians of ``--repeats``. Its ``cycles_per_gather`` (cores x
clock / gathers per second) times 8 is the cost of a sample that reads its 8 values by
gathers and does nothing else: the gather bound.

It then reads a run of ``scripts/bench_user_path.py`` on this CPU (``--rows``, default
figures/bench_user_path<suffix>.csv) and writes each configuration's samples per second per
core and cycles per sample (nominal samples: rays x voxels along the view x N; the clock is
/proc/cpuinfo's), beside the bound; the figure draws them.

Outputs: figures/bench_cycles{suffix}.{png,csv,json} (the gathers) and
figures/bench_cycles{suffix}_render.csv (the renders).

Usage: python scripts/bench_cycles.py [--suffix _amd] [--rows figures/bench_user_path_amd.csv]
"""

from __future__ import annotations

import csv
import statistics
import time
from pathlib import Path

import drjit as dr
import matplotlib
import mitsuba as mi
import numpy as np

from mi_opacorr import cpu, harness
from mi_opacorr.outputs import FIGURES, write_csv

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

NAME = "bench_cycles"
#: Table sizes (bytes) of the micro-benchmark: in L2, in L3, in memory.
TABLES = {"256 KiB": 256 * 2**10, "16 MiB": 16 * 2**20, "1 GiB": 2**30}
LANES = 2**22  # lanes of one gather kernel (4 M: many work blocks on every core)
GATHERS_PER_SAMPLE = 8  # a trilinear sample's corners
#: The goal: a gray sample at N >= 2 in at most this many cycles, on every view.
GOALS = {"gray_cycles_per_sample": 1.3}
#: Coherent indices: each packet of 16 lanes reads 16 neighbouring entries (a ray packet's
#: corners lie side by side), packets spread at random over the table.
PACKET = 16


def clock_hz() -> float:
    """The CPU clock /proc/cpuinfo reports (``cpu MHz``; the nominal rate of a VM)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                return float(line.split(":")[1]) * 1e6
    except OSError:
        pass
    return float("nan")


def gather_rate(table_bytes: int, coherent: bool, repeats: int) -> float:
    """Gathers per second: 8 float32 gathers a lane, summed."""
    entries = table_bytes // 4
    # a table in memory: ``zeros + 1`` would stay a literal, whose gathers fold away
    table = dr.arange(mi.Float, entries) * 1e-9
    rng = np.random.default_rng(8)
    if coherent:
        base = rng.integers(0, entries - PACKET * 8, LANES // PACKET) * 1
        index = (np.repeat(base, PACKET) + np.tile(np.arange(PACKET), LANES // PACKET))
    else:
        index = rng.integers(0, entries - 8, LANES)
    index = mi.UInt32(index.astype(np.uint32))
    dr.eval(table, index)
    offsets = [0, 1, 2, 3, 4, 5, 6, 7] if coherent else [0, 977, 1999, 3011, 4001, 5003, 6007,
                                                          7001]
    times = []
    for _ in range(1 + repeats):
        start = time.perf_counter()
        total = mi.Float(0.0)
        for k in offsets:  # (k * PACKET: the next row of the packet's neighbours)
            total += dr.gather(mi.Float, table, (index + k * (PACKET if coherent else 1))
                               % entries)
        dr.eval(total)
        dr.sync_thread()
        times.append(time.perf_counter() - start)
    return GATHERS_PER_SAMPLE * LANES / statistics.median(times[1:])


def render_rows(path: Path, hz: float, cores: int) -> list[dict]:
    """Cycles per sample of a bench_user_path run's configurations."""
    out = []
    with open(path) as f:
        for r in csv.DictReader(f):
            depth = {"-z": 2, "+z": 2, "-y": 1, "+y": 1, "-x": 0, "+x": 0}.get(r["view"])
            dims = [int(v) for v in r.get("dims", "").split("x")] if r.get("dims") else \
                [int(r["size"])] * 3
            voxels = dims[depth] if depth is not None else max(dims)
            samples = 512**2 * voxels * int(r["oversampling"])
            seconds = float(r["packed_ms"]) / 1e3
            out.append({"kind": r["kind"], "dims": "x".join(map(str, dims)),
                        "tf": r.get("tf", "thin ramp"), "transfer": r["transfer"],
                        "view": r["view"], "oversampling": r["oversampling"],
                        "msamples_per_s_per_core": f"{samples / seconds / cores / 1e6:.1f}",
                        "cycles_per_sample": f"{seconds * cores * hz / samples:.2f}"})
    return out


def plot(gathers: list[dict], renders: list[dict], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(9, 3.6), constrained_layout=True)
    for transfer, color in (("gray", "C0"), ("shaded", "C1")):
        sub = [r for r in renders if r["transfer"] == transfer]
        ax.plot(range(len(sub)), [float(r["cycles_per_sample"]) for r in sub], "o",
                color=color, ms=3, label=f"{transfer} renders")
    for g, style in zip(gathers, (":", "--", "-.", "-", (0, (1, 3)), (0, (5, 1))),
                        strict=False):
        ax.axhline(8 * float(g["cycles_per_gather"]), color="k", ls=style, lw=0.8,
                   label=f"8 gathers, {g['table']} {g['indices']}")
    ax.set_yscale("log")
    ax.set_xlabel("configuration (bench_user_path rows)")
    ax.set_ylabel("cycles per sample")
    ax.legend(fontsize=6, ncol=2)
    fig.savefig(path, dpi=120)


def configure(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--suffix", default="")
    parser.add_argument("--rows", default=None, help="a bench_user_path CSV of this CPU")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    hz, cores = clock_hz(), cpu.cpu_facts()["cores"]
    gathers = []
    for table, size in TABLES.items():
        for coherent in (True, False):
            rate = gather_rate(size, coherent, run.args.repeats)
            gathers.append({"table": table, "indices": "coherent" if coherent else "random",
                            "gathers_per_s": f"{rate:.3e}",
                            "cycles_per_gather": f"{cores * hz / rate:.3f}",
                            "cpu": cpu.describe()})
            print(gathers[-1], flush=True)
    rows_path = Path(run.args.rows or FIGURES / f"bench_user_path{run.args.suffix}.csv")
    renders = render_rows(rows_path, hz, cores) if rows_path.exists() else []
    if renders:
        write_csv(run.path(f"{run.args.suffix}_render"), renders)
    # the bound: a sample's 8 gathers at the most favourable rate measured
    bound = GATHERS_PER_SAMPLE * min(float(g["cycles_per_gather"]) for g in gathers)
    run.finish(gathers, plot=lambda p: plot(gathers, renders, p), suffix=run.args.suffix,
               clock_hz=hz, lanes=LANES, render_rows_from=str(rows_path) if renders else None,
               gather_bound_cycles=round(bound, 3), goals=GOALS)


if __name__ == "__main__":
    main()
