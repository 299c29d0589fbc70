"""mi-opacorr: opacity-corrected oversampled volume ray casting for Mitsuba 3.

Importing the package registers the ``opacorr`` integrator for the active Mitsuba variant (if
one is set) and again after every ``mi.set_variant``, so ``mi.load_file``/``mi.load_dict``
find it. Registration first checks the Dr.Jit backend: an ``llvm_*`` variant with a missing or
too old libLLVM raises :class:`BackendError` (with the fix) instead of aborting in the JIT.
"""

from __future__ import annotations

import importlib
import sys

import mitsuba as mi

from .backend import BackendError, check_variant_backend, llvm_version
from .corrections import register_correction

__all__ = ["BackendError", "llvm_version", "register", "register_correction", "set_variant",
           "PLUGIN_NAME"]
__version__ = "0.1.0"

#: Name under which the integrator is registered with Mitsuba.
PLUGIN_NAME = "opacorr"


def register() -> None:
    """(Re)define and register the ``opacorr`` integrator for the active variant.

    Idempotent. Mitsuba binds a Python plugin class to the variant active when the class was
    defined, so after a variant switch the integrator module is reloaded first.
    """
    variant = mi.variant()
    if variant is None:
        raise RuntimeError("mi_opacorr.register(): set a Mitsuba variant first, "
                           "e.g. mi_opacorr.set_variant('llvm_ad_rgb')")
    check_variant_backend(variant)
    module_name = f"{__name__}.integrator"
    module = sys.modules.get(module_name)
    if module is None:
        module = importlib.import_module(module_name)
    elif module.VARIANT != variant:
        module = importlib.reload(module)
    mi.register_integrator(PLUGIN_NAME, lambda props: module.OpacorrIntegrator(props))


def set_variant(variant: str) -> None:
    """Check the backend, then ``mi.set_variant(variant)`` (which registers ``opacorr``)."""
    check_variant_backend(variant)
    mi.set_variant(variant)
    register()  # also done by the variant callback; repeated here for an unchanged variant


def _on_variant_change(old: str | None, new: str | None) -> None:
    if new is not None:
        register()


mi.detail.add_variant_callback(_on_variant_change)
if mi.variant() is not None:
    register()
