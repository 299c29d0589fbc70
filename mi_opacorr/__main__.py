"""``python -m mi_opacorr`` runs the command line (see :mod:`mi_opacorr.cli`)."""

import sys

from .cli import main

sys.exit(main())
