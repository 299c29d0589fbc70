"""The integrator's docstring is its plugin reference: every property is documented, with
the default the code uses."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest


@pytest.fixture
def module(llvm):
    """The integrator module (it defines its class for the active variant)."""
    return importlib.import_module("mi_opacorr.integrator")


def documented_defaults(module) -> dict[str, str]:
    entries = re.split(r"\n\s*\* - ", module.OpacorrIntegrator.__doc__)[1:]
    out = {}
    for entry in entries:
        default = re.search(r"\(Default: (.*?)\)", " ".join(entry.split()))
        out[entry.split()[0]] = default.group(1) if default else ""
    return out


def test_every_property_is_documented(module):
    read = set(re.findall(r'props\.get\(\s*"(\w+)"', Path(module.__file__).read_text()))
    documented = documented_defaults(module)
    assert read, "no properties found: the regex is stale"
    assert read == set(documented), read ^ set(documented)
    for name in read - {"volume"}:
        assert documented[name], f"{name} has no (Default: ...)"


def test_scene_parameter_list_is_complete(module):
    from mi_opacorr.scenes import INTEGRATOR_PARAMETERS

    assert set(INTEGRATOR_PARAMETERS) == set(documented_defaults(module)) - {"volume"}


def test_documented_defaults_match_code(module):
    doc = documented_defaults(module)
    source = Path(module.__file__).read_text()
    assert doc["correction"] == f"``{module.DEFAULT_CORRECTION}``"
    assert doc["transfer"] == "``gray``" and module.TRANSFERS[0] == "gray"
    assert doc["termination_threshold"] == f"{module.DEFAULT_TERMINATION_THRESHOLD:g}"
    assert doc["oversampling"] == "1" and 'props.get("oversampling", 1)' in source
    assert doc["sample_offset"] == f"{module.DEFAULT_SAMPLE_OFFSET:g}"
    shading = module.shading
    assert doc["gradient"] == f"``{shading.DEFAULT_GRADIENT}``"
    assert doc["gradient_step"] == f"{shading.DEFAULT_GRADIENT_STEP:g}"
    for name in ("ambient", "diffuse", "specular", "shininess"):
        assert doc[name] == f"{getattr(shading, 'DEFAULT_' + name.upper()):g}", name
    assert doc["two_sided"] == "true" and 'props.get("two_sided", True)' in source
