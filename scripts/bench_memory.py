"""What a GiB costs on this machine before any rendering: the floor under load times.

Times, for ``--gib`` GiB: the first write to freshly allocated numpy memory (page faults;
numpy asks for huge pages for large arrays), the same for an array Dr.Jit allocated, a second
write to the same memory, reading a file from the page cache, and numpy's ``bincount`` of
8-bit data (the exact histogram the transfer-function presets need). Median of
``--repeats``, each in fresh memory.

Outputs: figures/bench_memory.{csv,json}.

Usage: python scripts/bench_memory.py [--gib 1] [--repeats 3]
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from mi_opacorr import harness

NAME = "bench_memory"


def timed(function) -> float:
    start = time.perf_counter()
    function()
    return time.perf_counter() - start


def drjit_first_write(size: int) -> float:
    """The first write to an array Dr.Jit allocated (through a numpy view of it)."""
    words = dr.empty(mi.UInt32, size // 4)
    dr.eval(words)
    view = np.asarray(words)
    return timed(lambda: view.fill(1))


def measure(size: int) -> dict[str, float]:
    fresh = np.empty(size, np.uint8)
    out = {"first_write_s": timed(lambda: fresh.fill(1)),
           "second_write_s": timed(lambda: fresh.fill(2))}
    out["drjit_first_write_s"] = drjit_first_write(size)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "data.raw"
        fresh.tofile(path)
        np.fromfile(path, np.uint8)  # into the page cache
        out["file_read_s"] = timed(lambda: np.fromfile(path, np.uint8))
    values = np.random.default_rng(0).integers(0, 256, size, dtype=np.uint8)
    out["bincount_uint8_s"] = timed(lambda: np.bincount(values, minlength=256))
    return out


def main() -> None:
    run = harness.start(NAME, __doc__, lambda p: (p.add_argument("--gib", type=float,
                                                                 default=1.0),
                                                  p.add_argument("--repeats", type=int,
                                                                 default=3)))
    size = int(run.args.gib * 2**30)
    results = [measure(size) for _ in range(run.args.repeats)]
    rows = [{"what": key, "gib": run.args.gib,
             "median_s": f"{statistics.median(r[key] for r in results):.3f}",
             "s_per_gib": f"{statistics.median(r[key] for r in results) / run.args.gib:.3f}"}
            for key in results[0]]
    for row in rows:
        print(row)
    run.finish(rows, repeats=run.args.repeats)


if __name__ == "__main__":
    main()
