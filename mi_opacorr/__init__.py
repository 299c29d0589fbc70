"""mi-opacorr: opacity-corrected oversampled volume ray casting for Mitsuba 3.

Importing the package registers the ``opacorr`` integrator for the active Mitsuba variant (if
one is set) and again after every ``mi.set_variant``, so ``mi.load_file``/``mi.load_dict``
find it. Registration first checks the Dr.Jit backend: an ``llvm_*`` variant with a missing or
too old libLLVM raises :class:`BackendError` (with the fix) instead of aborting in the JIT.
"""

from __future__ import annotations

from .backend import BackendError, llvm_version
from .bricks import render_bricked
from .corrections import register_correction
from .registration import PLUGIN_NAME, install, register, set_variant
from .volume_io import Volume, VolumeError, load_volume
from .volume_scenes import volume_scene

__all__ = ["BackendError", "PLUGIN_NAME", "Volume", "VolumeError", "llvm_version",
           "load_volume", "register", "register_correction", "render_bricked", "set_variant",
           "volume_scene"]
__version__ = "0.1.0"

install()
