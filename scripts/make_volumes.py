"""Generate the volumes the scene files read (``scenes/generated/*.vol``, git-ignored).

Marschner–Lobb is computed; the CT datasets are read from the data folder (``--data-dir``,
``$MI_OPACORR_DATA`` or ../shared/data, see its SOURCES.md) and stored as float32 ``.vol``.
Scene files in ``scenes/`` also make their volume on first use (``mi-opacorr render``,
sweeps); this script makes them ahead of time or anew (``--force``).

Usage: python scripts/make_volumes.py [marschner_lobb lobster lobster_small engine foot] [--force]
"""

from __future__ import annotations

import argparse
import sys

from mi_opacorr import datasets
from mi_opacorr.scenes import DEFAULT_GRID, ensure_generated

DEFAULT_NAMES = ["marschner_lobb", "lobster", "lobster_small", "engine", "foot"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=DEFAULT_NAMES)
    parser.add_argument("--data-dir", default=None, help="folder of the CT datasets")
    parser.add_argument("--force", action="store_true", help="rewrite existing volumes")
    parser.add_argument("--no-quantize", action="store_true", help="float ML values")
    args = parser.parse_args(argv)
    try:
        for name in args.names:
            if name == "marschner_lobb":
                name = f"marschner_lobb_{DEFAULT_GRID}{'_f32' if args.no_quantize else ''}"
            print(ensure_generated(name, args.data_dir, args.force))
    except (datasets.DataError, ValueError) as e:
        print(f"make_volumes: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
