"""Run every figure and table script in the order of the README's reproduction table.

Each script runs as its own process with the flags given here (the README's), its output
going to ``--out`` (default ``figures/``); a failing script is reported and the rest go on.
``--only`` and ``--skip`` take comma-separated script names; ``--list`` prints the plan.
Optional peers (VTK) are skipped unless installed.

Usage: python scripts/run_all.py [--out figures] [--only fig7_marschner_lobb,...] [--skip ...]
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import time
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parent

#: (script, extra flags), in the README's order: volumes first, then the figures and tables.
PLAN = [
    ("make_volumes", []), ("gold_convergence", []), ("fig7_marschner_lobb", []),
    ("render_ct", []), ("bench_shading", []), ("fig3_voxel_surfaces", []),
    ("fig4_example_voxel", []), ("fit_error", []), ("fit_error_protocols", []),
    ("bench_render", ["--repeats", "5"]),
    ("table1_speedup", ["--repeats", "5"]), ("oversampling_drift", []),
    ("error_vs_time", ["--repeats", "3"]), ("per_voxel_study", []), ("jitter_banding", []),
    ("bench_adjoint", []), ("bench_optimizations", []), ("bench_vtk", []),
    ("fit_volume", []), ("throughput", []), ("kernel_sizes", []), ("bench_transfer", []),
    ("fit_transfer", []), ("error_vs_time_tf", []), ("bench_skipping", []),
    ("bench_sample_loop", []), ("bench_skip_branch", []),
    ("bench_visible_shading", ["--suffix", "_zen3"]),
    ("bench_packet_width", ["--suffix", "_zen3"]),
    ("bench_frame_cost", ["--suffix", "_zen3"]),
    ("bench_loop_iterations", ["--suffix", "_zen3"]), ("bench_storage", []),
    ("bench_memory", []), ("bench_develop", []),
    ("bench_view_bound", []),
    ("bench_view_bound", ["--size", "1024", "--repeats", "3", "--suffix", "_1024"]),
    ("bench_scale", ["--sizes", "128,256,512,1024"]),
    ("bench_user_path", ["--views=-z,+x,oblique", "--repeats", "2"]),
    ("bench_user_path", ["--views=-x,+y,-y,+z", "--repeats", "2", "--no-float32",
                         "--suffix", "_more_views"]),
    ("bench_user_path", ["--sizes", "512", "--kinds", "random", "--oversamplings", "2",
                         "--rows", "--uniform", "--repeats", "3", "--suffix", "_views"]),
    ("bench_user_path", ["--sizes", "128,512", "--oversamplings", "1,2",
                         "--views=-z,+x,oblique", "--no-vtk", "--no-float32", "--rows",
                         "--repeats", "3", "--suffix", "_ray_order"]),
    ("bench_user_path", ["--sizes", "1024", "--kinds", "random", "--oversamplings", "1,2,5",
                         "--views=-z,+x,oblique", "--repeats", "3", "--no-float32",
                         "--suffix", "_1024"]),
    ("bench_user_path", ["--sizes", "1024", "--kinds", "random", "--oversamplings", "1,2,5",
                         "--views=-x,+y,-y,+z", "--repeats", "3", "--no-float32",
                         "--suffix", "_1024_views"]),
    ("bench_user_path", ["--sizes", "128,512", "--kinds", "random16",
                         "--views=-z,+x,oblique", "--oversamplings", "1,2,5", "--repeats", "2",
                         "--suffix", "_16bit"]),
    ("bench_user_path", ["--sizes", "128,512", "--kinds", "random16", "--transfers", "gray",
                         "--oversamplings", "1,2,5", "--views=-z,+x,oblique", "--no-vtk",
                         "--no-float32", "--plain", "--wide-face-words", "--repeats", "3",
                         "--suffix", "_16bit_faces"]),
    ("bench_user_path", ["--sizes", "128,512", "--kinds", "random", "--oversamplings", "1,5",
                         "--views=-z,oblique", "--no-vtk", "--plain", "--repeats", "3",
                         "--suffix", "_levers"]),
    ("bench_user_path", ["--sizes", "128", "--no-vtk", "--repeats", "5",
                         "--suffix", "_in_cache"]),
    ("bench_user_path", ["--sizes", "128,512", "--kinds", "random", "--transfers", "gray",
                         "--oversamplings", "1,2,5", "--views=-z,+x,oblique", "--no-vtk",
                         "--no-float32", "--corner-tables", "--no-reuse", "--no-axis",
                         "--repeats", "5", "--suffix", "_corner_tables"]),
    ("bench_user_path", ["--sizes", "512", "--kinds", "structured", "--transfers", "shaded",
                         "--oversamplings", "1,2,5", "--views=-z,+x", "--no-vtk",
                         "--no-float32", "--no-reuse", "--repeats", "3",
                         "--suffix", "_shaded_reuse"]),
    ("bench_user_path", ["--sizes", "1024", "--kinds", "random", "--transfers", "shaded",
                         "--oversamplings", "2,5", "--views=-z,+x,oblique", "--no-vtk",
                         "--no-float32", "--no-reuse", "--repeats", "1",
                         "--suffix", "_shaded_cells"]),
    ("bench_user_path", ["--sizes", "1024", "--kinds", "random", "--transfers", "gray",
                         "--oversamplings", "1,2,5", "--views=+x,-x", "--no-vtk",
                         "--no-float32", "--no-row-words", "--repeats", "3",
                         "--suffix", "_row_words"]),
    ("bench_user_path", ["--sizes", "1024", "--kinds", "random", "--transfers", "shaded",
                         "--oversamplings", "1,2,5", "--views=-z,+x,oblique", "--no-vtk",
                         "--no-float32", "--no-row-reads", "--repeats", "3",
                         "--suffix", "_row_reads"]),
    ("bench_user_path", ["--sizes", "128,512", "--kinds", "structured", "--oversamplings",
                         "2,4,8", "--views=+x,-z,oblique", "--no-vtk", "--no-float32",
                         "--polynomial", "--repeats", "5", "--suffix", "_lacroute"]),
    ("surface_cut", []), ("ct_on_table", []), ("bench_self_shadows", []),
    ("bench_viewer", []), ("bench_viewer_browser", []), ("bench_slab_files", []),
    ("bench_bricks", []),
    ("cold_test_run", ["--warm"]),
]

#: Scripts whose optional peer must be importable.
NEEDS = {"bench_vtk": "vtk", "bench_user_path": "vtk"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="output folder (default: figures/)")
    parser.add_argument("--only", default="", help="comma-separated scripts to run")
    parser.add_argument("--skip", default="", help="comma-separated scripts to leave out")
    parser.add_argument("--list", action="store_true", help="print the plan and stop")
    args = parser.parse_args(argv)
    only = {s for s in args.only.split(",") if s}
    skip = {s for s in args.skip.split(",") if s}
    unknown = (only | skip) - {name for name, _ in PLAN}
    if unknown:
        print(f"run_all: unknown script {sorted(unknown)[0]!r}; scripts: "
              + ", ".join(name for name, _ in PLAN), file=sys.stderr)
        return 2
    plan = [(n, f) for n, f in PLAN if (not only or n in only) and n not in skip]
    failed = []
    for name, flags in plan:
        if name in NEEDS and importlib.util.find_spec(NEEDS[name]) is None:
            print(f"skip {name}: needs {NEEDS[name]} (pip install -e .[bench])")
            continue
        command = [sys.executable, str(SCRIPTS / f"{name}.py"), *flags]
        if args.out and name != "make_volumes":
            command += ["--out", args.out]
        if args.list:
            print(" ".join(command))
            continue
        start = time.perf_counter()
        code = subprocess.run(command).returncode
        print(f"{'ok' if code == 0 else 'FAILED'} {name} ({time.perf_counter() - start:.0f} s)",
              flush=True)
        if code:
            failed.append(name)
    if failed:
        print("run_all: failed: " + ", ".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
