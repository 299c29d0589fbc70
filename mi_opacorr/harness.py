"""The shared frame of the scripts in ``scripts/``: flags, variant, outputs, grids.

Every figure or table script does the same around its own computation: parse its flags plus
``--variant`` (default ``llvm_ad_rgb``) and ``--out`` (default ``figures/``), set the variant,
time the run, and write ``<name>.csv`` (the data), ``<name>.json`` (machine facts, variant,
wall time, the flags, the plan cache and what the script adds) and usually ``<name>.png``.
Its renders plan from a cache folder of the run's own (:func:`own_plan_cache`), never from
plans an earlier run or older code left in the user's cache. A parameter grid of
a scene file goes through :func:`sweep_rows` (one :func:`mi_opacorr.sweep.run`), timed by the
rule of :mod:`mi_opacorr.timing`::

    run = harness.start("bench_render", __doc__, configure=lambda p: p.add_argument(...))
    rows = ...
    run.finish(rows, plot=lambda path: draw(rows, path), repeats=run.args.repeats)
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from .outputs import FIGURES, write_csv, write_sidecar
from .planner import CACHE_DIR_VARIABLE
from .registration import set_variant
from .sweep import read_metrics
from .sweep import run as run_sweep

DEFAULT_VARIANT = "llvm_ad_rgb"


class Run:
    """One script run: its flags, its output folder and its clock."""

    def __init__(self, name: str, args: argparse.Namespace) -> None:
        self.name = name
        self.args = args
        self.out = Path(args.out)
        self.started = time.perf_counter()
        self.plan_cache = own_plan_cache()

    def path(self, suffix: str = "", ext: str = "csv") -> Path:
        """``<out>/<name><suffix>.<ext>``."""
        return self.out / f"{self.name}{suffix}.{ext}"

    def finish(self, rows: list[dict], *, plot: Callable[[Path], object] | None = None,
               suffix: str = "", **info) -> None:
        """Write the CSV, the PNG (``plot(path)``) and the JSON sidecar."""
        self.out.mkdir(parents=True, exist_ok=True)
        write_csv(self.path(suffix, "csv"), rows)
        if plot is not None:
            plot(self.path(suffix, "png"))
        flags = {k: v for k, v in vars(self.args).items() if k not in ("out",)}
        write_sidecar(self.path(suffix, "json"), time.perf_counter() - self.started,
                      flags=flags, plan_cache=self.plan_cache, **info)


def own_plan_cache() -> str:
    """What the run's renders plan from: the folder ``$MI_OPACORR_CACHE_DIR`` names where it
    is set (runs that share plans on purpose, e.g. the user's second load), else a new empty
    folder for this run alone, removed when it ends: an earlier run's plans (or those an
    older planner measured) in the user's cache would otherwise be what a figure times."""
    if os.environ.get(CACHE_DIR_VARIABLE):
        return os.environ[CACHE_DIR_VARIABLE]
    folder = tempfile.mkdtemp(prefix="mi-opacorr-plans-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    os.environ[CACHE_DIR_VARIABLE] = folder
    return "fresh (this run's own)"


@contextlib.contextmanager
def plan_cache_folder() -> Iterator[str]:
    """A new empty plan cache for the block (a planner measured from scratch inside it), the
    run's own restored after it."""
    before = os.environ.get(CACHE_DIR_VARIABLE)
    with tempfile.TemporaryDirectory(prefix="mi-opacorr-plans-") as folder:
        os.environ[CACHE_DIR_VARIABLE] = folder
        try:
            yield folder
        finally:
            if before is None:
                del os.environ[CACHE_DIR_VARIABLE]
            else:
                os.environ[CACHE_DIR_VARIABLE] = before


def start(name: str, doc: str | None, configure: Callable | None = None,
          argv: list[str] | None = None) -> Run:
    """Parse the script's flags (``configure(parser)`` adds its own), set the variant."""
    parser = argparse.ArgumentParser(description=(doc or name).strip().splitlines()[0])
    parser.add_argument("--variant", default=DEFAULT_VARIANT, help="Mitsuba variant")
    parser.add_argument("--out", default=str(FIGURES), help="output folder (default figures/)")
    if configure is not None:
        configure(parser)
    args = parser.parse_args(argv)
    set_variant(args.variant)
    return Run(name, args)


def sweep_rows(scene: Path, parameters: dict, *, fixed: dict | None = None,
               cells: list | None = None, reference="none", repeats: int = 3,
               timing: str = "interleaved", log=None) -> list[dict]:
    """The rows of ``metrics.csv`` of a sweep of ``scene`` over ``parameters`` (every
    combination, then ``cells``), rendered in a temporary folder: median wall, kernel and
    compile times, mean intensity, and errors against ``reference`` unless it is ``"none"``
    (see :mod:`mi_opacorr.sweep`)."""
    spec = {"sweep": {"name": "grid", "scenes": [str(scene)], "reference": reference,
                      "timing": timing, "repeats": repeats},
            "fixed": dict(fixed or {}), "parameters": parameters, "cells": list(cells or [])}
    with tempfile.TemporaryDirectory(prefix="mi-opacorr-sweep-") as tmp:
        folder = run_sweep(spec, out=Path(tmp), log=log or (lambda _: None))
        return read_metrics(folder)
