"""The parameter table is the one source: the plugin reference (docstring), docs/parameters.md,
the default scene's and the CLI's keys and the integrator's properties all follow it."""

from __future__ import annotations

import importlib
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest
from helpers import scene_dict, volume_dict

from mi_opacorr import parameters
from mi_opacorr.parameters import PARAMETERS, Derived
from mi_opacorr.scenes import DEFAULT_SCENE_PARAMETERS, SCENES_DIR

PARAMETERS_DOC = Path(__file__).resolve().parents[1] / "docs" / "parameters.md"

#: A value other than the default for each parameter, valid for a 4^3 test volume.
NON_DEFAULTS = {
    "correction": "lacroute", "preintegration_resolution": 17, "jitter": True,
    "oversampling": 3, "unit_step": 0.25, "sample_offset": 0.25, "max_value": 7.0,
    "transfer": "shaded", "gradient": "sample", "gradient_step": 0.5, "lookup_memory": 0.5,
    "ambient": 0.3, "diffuse": 0.4, "specular": 0.6, "shininess": 7.0,
    "base_color": (0.5, 0.25, 1.0),
    "two_sided": False, "termination_threshold": 0.5, "opacity_points": "0 0 3 0.5",
    "color_points": "0 1 0 0 3 0 0 1", "transfer_function": "window", "window_low": 0.5,
    "window_high": 2.5, "empty_space_skipping": False, "ray_order": "rows",
    "read_strategy": "values", "scene_light": "composite", "self_shadows": "exact",
    "shadow_step": 0.5, "dynamic": True,
}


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


def test_docstring_documents_every_parameter_with_its_default(module):
    documented = documented_defaults(module)
    assert set(documented) == {"volume"} | {p.name for p in PARAMETERS}
    for p in PARAMETERS:
        assert documented[p.name] == parameters.format_default(p), p.name


def test_every_parameter_reaches_the_integrator(llvm, write_grid):
    """Each table entry is read as a property (Mitsuba rejects unread ones) and kept."""
    assert set(NON_DEFAULTS) == {p.name for p in PARAMETERS}, "update NON_DEFAULTS"
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(np.ones((4, 4, 4)))),
                                    **NON_DEFAULTS))
    integrator = scene.integrator()
    for name, value in NON_DEFAULTS.items():
        assert getattr(integrator, name) == value, name


def test_defaults_are_the_tables(llvm, write_grid):
    data = np.arange(64, dtype=np.float32).reshape(4, 4, 4)
    integrator = mi.load_dict(scene_dict(volume_dict(write_grid(data)))).integrator()
    for p in PARAMETERS:
        if not isinstance(p.default, Derived):
            assert getattr(integrator, p.name) == p.default, p.name
    assert integrator.max_value == 63.0 and integrator.unit_step == pytest.approx(0.25)


def test_traversed_parameters_are_the_differentiable_ones(llvm, write_grid):
    scene = mi.load_dict(scene_dict(volume_dict(write_grid(np.ones((4, 4, 4))))))
    keys = {k.split(".", 1)[1] for k in mi.traverse(scene).keys() if k.startswith("integrator")}
    assert keys == {"volume.data"} | set(parameters.DIFFERENTIABLE)
    with_tf = mi.load_dict(scene_dict(volume_dict(write_grid(np.ones((4, 4, 4)))),
                                      opacity_points="0 0 1 1", color_points="0 1 1 1"))
    keys = {k.split(".", 1)[1] for k in mi.traverse(with_tf).keys() if "integrator" in k}
    assert {"opacity_values", "color_values"} <= keys


def test_parameter_reference_is_generated_from_the_table():
    text = PARAMETERS_DOC.read_text(encoding="utf-8")
    block = re.search(r"<!-- parameters:begin -->\n(.*?)\n<!-- parameters:end -->", text,
                      re.DOTALL)
    assert block, "docs/parameters.md lacks the generated parameter table markers"
    assert block.group(1).strip() == parameters.markdown_table().strip(), (
        "docs/parameters.md is stale: python -m mi_opacorr.docgen")


def test_default_scene_and_scene_files_offer_table_keys():
    assert set(DEFAULT_SCENE_PARAMETERS) == {"resolution", "grid"} | set(parameters.SCENE_KEYS)
    for path in SCENES_DIR.glob("*.xml"):
        root = ET.parse(path).getroot()
        declared = {d.get("name") for d in root.iter("default")}
        integrator = root.find("integrator")
        own = {"volume"}
        if integrator.get("type") != "opacorr":  # volpath over the volume as a medium
            integrator = root.find(".//medium[@type='opacorr_medium']")
            own |= {"albedo"}
        used = {e.get("name") for e in integrator  # the nested integrator is a child object
                if e.get("name") not in own and e.tag != "integrator"}
        assert used <= set(parameters.SCENE_KEYS), (path.name, used - set(parameters.SCENE_KEYS))
        for e in integrator:  # every $reference is a declared <default>
            value = e.get("value", "")
            assert not value.startswith("$") or value[1:] in declared, (path.name, value)


def test_to_string_shows_the_parameters_that_matter(llvm, write_grid):
    volume = volume_dict(write_grid(np.ones((4, 4, 4))))
    gray = str(mi.load_dict(scene_dict(volume, correction="lacroute")).integrator())
    assert "correction = 'lacroute'" in gray and "resolution = [4, 4, 4]" in gray
    assert "ambient" not in gray and "preintegration_resolution" not in gray
    shaded = str(mi.load_dict(scene_dict(volume, transfer="shaded",
                                         nested={"type": "path"})).integrator())
    assert "ambient = " in shaded and "nested = " in shaded


#: Words for the project's builders, not its users: issue and session numbers, process notes,
#: the builders' own notes.
PROCESS_WORDS = re.compile(r"\bissues? #?\d+|\bsession \d+|\bnot committed\b|"
                           r"\.\./shared/(PEERS|STYLE|MITSUBA_NOTES|BROWSER_NOTES)\.md",
                           re.IGNORECASE)


def test_docs_help_and_scripts_speak_to_users():
    root = Path(__file__).resolve().parents[1]
    files = [root / "README.md", *(root / "docs").rglob("*.md"), *(root / "scripts").glob("*.py"),
             *(root / "mi_opacorr").rglob("*.py")]
    found = [f"{f.relative_to(root)}:{n}: {m.group(0)}" for f in files
             for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1)
             for m in [PROCESS_WORDS.search(line)] if m]
    assert found == []
    from mi_opacorr.cli import build_parser
    parser = build_parser()
    texts = [parser.format_help(), *(a.format_help() for a in parser._subparsers._group_actions[0]
                                      .choices.values())]
    assert not any(PROCESS_WORDS.search(t) for t in texts)
