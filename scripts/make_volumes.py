"""Generate the volumes the scenes in scenes/ read: scenes/generated/<name>.vol.

* ``marschner_lobb_64.vol``: the Marschner–Lobb function (f_M = 6, alpha = 0.25) sampled at
  the cell centres of a 64^3 grid on [-1, 1]^3, scaled to 0..255 and rounded to integers like
  an 8-bit dataset (``--no-quantize`` keeps the float values).
* one ``.vol`` per CT dataset (lobster, engine, foot, ...) converted from the raw files in the
  data folder (``--data-dir``, ``$MI_OPACORR_DATA`` or ../shared/data); the data are not
  copied into the repository, the generated folder is git-ignored.

Usage: ``python scripts/make_volumes.py [--data-dir DIR] [--force] [NAME ...]``
(names: ``marschner_lobb`` and the datasets of ``mi_opacorr.datasets.DATASETS``; default: ML
plus lobster, engine, foot).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mi_opacorr import datasets
from mi_opacorr.scenes import GENERATED_DIR, ensure_marschner_lobb
from mi_opacorr.volumes import write_vol

DEFAULT_NAMES = ["marschner_lobb", "lobster", "engine", "foot"]


def make(name: str, folder: str | None, force: bool, quantize: bool = True) -> Path:
    if name == "marschner_lobb":
        path = ensure_marschner_lobb(quantize=quantize)
        if force:
            path.unlink()
            path = ensure_marschner_lobb(quantize=quantize)
        return path
    path = GENERATED_DIR / f"{name}.vol"
    if force or not path.exists():
        data, _ = datasets.load_dataset(name, folder)  # raises before touching the old file
        write_vol(path, data.astype("float32"))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=DEFAULT_NAMES)
    parser.add_argument("--data-dir", default=None, help="folder of the CT datasets")
    parser.add_argument("--force", action="store_true", help="rewrite existing volumes")
    parser.add_argument("--no-quantize", action="store_true", help="float ML values")
    args = parser.parse_args(argv)
    try:
        for name in args.names:
            print(make(name, args.data_dir, args.force, not args.no_quantize))
    except (datasets.DataError, ValueError) as e:
        print(f"make_volumes: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
