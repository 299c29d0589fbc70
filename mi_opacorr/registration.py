"""Registering the ``opacorr`` integrator with Mitsuba, for the active variant and again after
every ``mi.set_variant`` (Mitsuba binds a Python plugin class to one variant). Registration
first checks the Dr.Jit backend: an ``llvm_*`` variant with a missing or too old libLLVM
raises :class:`~mi_opacorr.backend.BackendError` (with the fix) instead of aborting in the
JIT."""

from __future__ import annotations

import importlib
import sys

import mitsuba as mi

from .backend import check_variant_backend

#: Name under which the integrator is registered with Mitsuba.
PLUGIN_NAME = "opacorr"

_INTEGRATOR_MODULE = "mi_opacorr.integrator"
_GRID_MODULE = "mi_opacorr.compact_grid"
_MEDIUM_MODULE = "mi_opacorr.medium"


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
    # the plugin modules define their classes for the variant active when they are imported:
    # imported here, at registration, and reloaded after a switch (not module-level imports)
    grid = _module_for(_GRID_MODULE, variant)
    mi.register_texture(grid.PLUGIN_NAME, lambda props: grid.OpacorrGrid(props))
    module = _module_for(_INTEGRATOR_MODULE, variant)
    mi.register_integrator(PLUGIN_NAME, lambda props: module.OpacorrIntegrator(props))
    medium = _module_for(_MEDIUM_MODULE, variant)
    mi.register_medium(medium.PLUGIN_NAME, lambda props: medium.OpacorrMedium(props))


def _module_for(name: str, variant: str):
    """The plugin module ``name`` with its classes defined for ``variant``."""
    module = sys.modules.get(name)
    if module is None:
        return importlib.import_module(name)
    return module if module.VARIANT == variant else importlib.reload(module)


def set_variant(variant: str) -> None:
    """Check the backend, then ``mi.set_variant(variant)`` (which registers ``opacorr``)."""
    check_variant_backend(variant)
    mi.set_variant(variant)
    register()  # also done by the variant callback; repeated here for an unchanged variant


def _on_variant_change(old: str | None, new: str | None) -> None:
    if new is not None:
        register()


def install() -> None:
    """Register now (if a variant is set) and after every variant switch."""
    mi.detail.add_variant_callback(_on_variant_change)
    if mi.variant() is not None:
        register()
