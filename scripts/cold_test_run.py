"""The README's test command as a new user runs it: an empty Dr.Jit kernel cache.

Runs ``python -m pytest`` (the README's test command after set-up) in a fresh process with
``DRJIT_CACHE_DIR`` pointed at a new empty folder, so every kernel the suite traces is
compiled (what a fresh machine, a fresh HOME and CI pay), then, with ``--warm``, once more
on the cache the first run filled, and, with ``--serial``, cold once more in one process
(``-n 0``: no xdist workers, on another empty cache) to weigh what the workers buy. Records
the wall time, the counts, and pytest's slowest test phases of each run.

Outputs: figures/cold_test_run.{csv,json} (no figure: the CSV is the table of slow tests).

Usage: python scripts/cold_test_run.py [--warm] [--serial] [--slowest 25]
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mi_opacorr import harness

NAME = "cold_test_run"
ROOT = Path(__file__).resolve().parents[1]
#: pytest's summary line, e.g. "656 passed, 70 skipped, 1 deselected in 319.20s (0:05:19)".
SUMMARY = re.compile(r"^=*\s*(?P<counts>\d+ \w+.*) in (?P<seconds>[\d.]+)s")
#: One line of pytest's --durations report: "26.66s call     tests/test_x.py::test_y[a]".
DURATION = re.compile(r"^(?P<seconds>[\d.]+)s\s+(?P<phase>setup|call|teardown)\s+(?P<test>\S.*)$")


def run_suite(cache_dir: str, slowest: int, serial: bool = False
              ) -> tuple[float, dict, list[dict]]:
    """One pytest run of the whole suite on ``cache_dir`` (``serial``: in one process, no
    xdist workers): (wall s, counts, slowest phases)."""
    env = {**os.environ, "DRJIT_CACHE_DIR": cache_dir}
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
               f"--durations={slowest}", "--durations-min=0", *(["-n", "0"] if serial else [])]
    started = time.perf_counter()
    result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    counts, rows = {}, []
    for line in result.stdout.splitlines():
        if match := DURATION.match(line.strip()):
            rows.append({"phase": match["phase"], "test": match["test"],
                         "seconds": float(match["seconds"])})
        elif match := SUMMARY.match(line.strip()):
            counts = {word: int(n) for n, word in re.findall(r"(\d+) (\w+)", match["counts"])}
    if result.returncode != 0 or not counts:
        sys.exit(f"cold_test_run: pytest exited with {result.returncode}:\n"
                 + "\n".join(result.stdout.splitlines()[-30:]))
    return wall, counts, rows


def configure(parser) -> None:
    parser.add_argument("--warm", action="store_true",
                        help="rerun on the filled cache (what a second run pays)")
    parser.add_argument("--serial", action="store_true",
                        help="a cold run in one process too (-n 0: what the workers buy)")
    parser.add_argument("--slowest", type=int, default=25, help="slowest test phases kept")


def main() -> None:
    run = harness.start(NAME, __doc__, configure)
    rows, runs = [], {}
    # (name, serial): cold, then warm on the cache cold filled; a serial run on a cache of its own
    caches = [[("cold", False)] + ([("warm", False)] if run.args.warm else [])]
    if run.args.serial:
        caches.append([("cold_serial", True)])
    for runs_on_one_cache in caches:
        with tempfile.TemporaryDirectory(prefix="drjit-cache-") as cache:
            for kind, serial in runs_on_one_cache:
                wall, counts, slow = run_suite(cache, run.args.slowest, serial)
                runs[kind] = {"wall_s": round(wall, 1), **counts}
                print(kind, runs[kind], flush=True)
                rows += [{"cache": kind, **r, "seconds": f"{r['seconds']:.2f}"} for r in slow]
    run.finish(rows, runs=runs, command="python -m pytest (DRJIT_CACHE_DIR: a new empty folder)")


if __name__ == "__main__":
    main()
