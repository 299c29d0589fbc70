"""Every figure records the code that produced it (mi_opacorr.provenance), and a change to
that code after the run is found."""

from __future__ import annotations

import json

from mi_opacorr import docgen, provenance


def test_a_record_names_the_package_modules_and_finds_their_changes(tmp_path, monkeypatch):
    record = provenance.record()
    assert "mi_opacorr/provenance.py" in record["files"]
    assert record["revision"] is None or len(record["revision"]) == 40
    assert provenance.changed(record) == []
    # a module edited after the run: its file is named
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    (tmp_path / "mi_opacorr").mkdir()
    module = tmp_path / "mi_opacorr" / "m.py"
    module.write_text("A = 1\n")
    recorded = {"files": {"mi_opacorr/m.py": provenance.file_hash(module)}}
    assert provenance.changed(recorded) == []
    module.write_text("A = 2\n")
    assert provenance.changed(recorded) == ["mi_opacorr/m.py"]
    assert provenance.changed(None) == ["(no record)"]


def test_a_record_names_the_sibling_scripts_a_run_imported(monkeypatch):
    """A benchmark that builds its scenes through another script's functions records that
    script too: a change to the sibling marks the run stale."""
    monkeypatch.syspath_prepend(str(provenance.SCRIPTS))
    monkeypatch.delitem(__import__("sys").modules, "bench_planner", raising=False)
    __import__("bench_planner")
    assert "scripts/bench_planner.py" in provenance.record()["code"]


def test_a_comment_or_docstring_edit_is_no_change_a_code_edit_is(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "ROOT", tmp_path)
    (tmp_path / "mi_opacorr").mkdir()
    module = tmp_path / "mi_opacorr" / "m.py"
    module.write_text('"""Module."""\n\n\ndef f(x):\n    """Doc."""\n    return x + 1\n')
    recorded = {"files": {}, "code": {"mi_opacorr/m.py": provenance.code_hash(module)}}
    module.write_text('"""Module, reworded."""\n\n\ndef f(x):  # why\n    """Other."""\n\n'
                      '    return x + 1\n')
    assert provenance.changed(recorded) == []
    module.write_text('"""Module."""\n\n\ndef f(x):\n    """Doc."""\n    return x + 2\n')
    assert provenance.changed(recorded) == ["mi_opacorr/m.py"]
    module.write_text('"""Module."""\n\n\ndef f(x):\n    return "Doc."\n')  # a string returned
    assert provenance.changed(recorded) == ["mi_opacorr/m.py"]
    # a record without code hashes is compared by bytes
    assert provenance.changed({"files": {"mi_opacorr/m.py": "0" * 16}}) == ["mi_opacorr/m.py"]


def test_docgen_lists_the_quoted_runs_whose_code_changed(tmp_path, monkeypatch):
    figures, sources = tmp_path / "figures", tmp_path / "docs" / "src"
    figures.mkdir()
    sources.mkdir(parents=True)
    (sources / "x.md").write_text("{{a.csv : v}} and {{b.json : wall_time_s}}\n")
    fresh = provenance.record()
    (figures / "a.json").write_text(json.dumps({"provenance": fresh}))
    old = {"files": fresh["files"],
           "code": {**fresh["code"], "mi_opacorr/provenance.py": "0" * 16}}
    (figures / "b.json").write_text(json.dumps({"provenance": old}))
    monkeypatch.setattr(docgen, "FIGURES", figures)
    monkeypatch.setattr(docgen, "SOURCES", sources)
    monkeypatch.setattr(docgen, "OUTPUTS", {})
    assert docgen.stale_runs() == {"b.json": ["mi_opacorr/provenance.py"]}


def test_docgen_marks_the_numbers_of_stale_runs(tmp_path, monkeypatch):
    """A number from a run whose code changed since is marked (a summary CSV by its run's
    sidecar), the document ends with the note; a run's machine and fresh runs are not."""
    figures = tmp_path / "figures"
    figures.mkdir()
    fresh = provenance.record()
    stale = {"files": fresh["files"],
             "code": {**fresh["code"], "mi_opacorr/provenance.py": "0" * 16}}
    (figures / "fresh_run.json").write_text(json.dumps({"provenance": fresh,
                                                        "machine": {"cpu": "X"}}))
    (figures / "fresh_run.csv").write_text("v\n1\n")
    (figures / "stale_run.json").write_text(json.dumps({"provenance": stale, "n": 2,
                                                        "machine": {"cpu": "Y"}}))
    (figures / "stale_run_summary.csv").write_text("v\n3\n")
    monkeypatch.setattr(docgen, "FIGURES", figures)
    text = docgen.render("{{fresh_run.csv : v}} {{stale_run.json : n}} "
                         "{{stale_run_summary.csv : v}} on {{stale_run.json : machine.cpu}}")
    assert text == "1 2† 3† on Y" + docgen.STALE_NOTE
    assert docgen.render("{{fresh_run.csv : v}} on {{fresh_run.json : machine.cpu}}") == \
        "1 on X"
    assert docgen.sidecar_of("stale_run_summary.csv") == figures / "stale_run.json"
    assert docgen.sidecar_of("other.csv") is None
