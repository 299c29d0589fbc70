"""The README and ``docs/`` are generated: every number they quote is a tag in a template
(``docs/src/*.md``) that reads it from a CSV or JSON in ``figures/``, so the text cannot drift
from the data (``tests/test_docgen.py`` rebuilds them and compares).

A tag is ``{{FILE : WHAT : FILTERS : FORMAT}}`` (the last two optional):

- ``FILE``: a CSV or JSON file in ``figures/`` (e.g. ``fig7_marschner_lobb.csv``).
- ``WHAT``: for a CSV a column, quoting the one row the filters select, or ``min(col)``,
  ``max(col)``, ``mean(col)``, ``median(col)``, ``sum(col)``, ``range(col)`` (``a–b``),
  ``list(col)``
  (distinct values, comma-separated), ``argmin(col, key)`` / ``argmax(col, key)`` (the
  ``key`` of the row with the smallest / largest ``col``: a ranking the text states, computed)
  or ``count`` over the selected rows; for a JSON a
  dotted key path (``machine.cpu``, list items by index).
- ``FILTERS``: ``column=value`` pairs separated by spaces, quoted where a value has spaces
  (``panel="ML vs gold, offset 0.5"``); a value compares as a number when both sides are
  numbers, as text otherwise; ``column=a|b`` takes either.
- ``FORMAT``: a Python format spec (``.5f``, ``.2e``, ``.0f``), prefixed ``ms`` for seconds
  shown in milliseconds or ``%`` for a fraction in percent; default: the value as stored.

``{{parameters}}`` is the parameter table (:func:`mi_opacorr.parameters.markdown_table`).
Run ``python -m mi_opacorr.docgen`` after rerunning a script; a tag that matches no row, or
several without an aggregate, is an error naming the tag. A number from a run whose code has
changed since (:mod:`mi_opacorr.provenance`; a file without a sidecar belongs to the run whose
sidecar's name is its name's longest prefix, e.g. ``bench_user_path_zen3_summary.csv`` to
``bench_user_path_zen3.json``) is marked :data:`STALE_MARK`, and a document with one ends with
:data:`STALE_NOTE`; a run's machine (``machine.*``) is not marked. ``--stale`` lists those runs
and the files that changed.
"""

from __future__ import annotations

import csv
import json
import math
import re
import shlex
import statistics
import sys
from functools import cache
from pathlib import Path

from . import provenance
from .parameters import markdown_table

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "figures"
SOURCES = ROOT / "docs" / "src"

#: Template -> generated file (relative to the repository root).
OUTPUTS = {"README.md": "README.md"}

TAG = re.compile(r"\{\{(.+?)\}\}", re.DOTALL)
AGGREGATES = {"min": min, "max": max, "median": statistics.median, "mean": statistics.fmean,
              "sum": math.fsum}


#: The mark after a number whose run's code has changed since the run, and the note that
#: ends a document with one.
STALE_MARK = "†"
STALE_NOTE = ("\n† From a run of code that has changed since: `python -m mi_opacorr.docgen "
              "--stale` names the runs and the files; rerunning a run's script updates its "
              "numbers.\n")


class DocError(ValueError):
    """A tag that does not resolve to one value: one line, the tag and why."""


def outputs() -> dict[Path, Path]:
    """Every template and the file generated from it: README.md, docs/*.md."""
    pairs = {SOURCES / src: ROOT / dst for src, dst in OUTPUTS.items()}
    for template in sorted(SOURCES.glob("*.md")):
        if template.name not in OUTPUTS:
            pairs[template] = ROOT / "docs" / template.name
    return pairs


@cache
def _rows(name: str) -> list[dict]:
    with open(FIGURES / name, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@cache
def _json(name: str):
    return json.loads((FIGURES / name).read_text(encoding="utf-8"))


def _number(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return None


def _matches(row: dict, column: str, wanted: str) -> bool:
    if column not in row:
        raise DocError(f"no column {column!r}")
    value = row[column]
    for option in wanted.split("|"):
        a, b = _number(value), _number(option)
        if (a is not None and b is not None and a == b) or value == option:
            return True
    return False


def _format(value, spec: str) -> str:
    if not spec:
        return str(value)
    number = _number(value)
    if spec.startswith("ms") and number is not None:  # seconds shown as milliseconds
        return format(1e3 * number, spec[2:])
    if spec.startswith("%") and number is not None:  # a fraction shown as a percentage
        return format(1e2 * number, spec[1:])
    text = format(number if number is not None else value, spec)
    return text.rstrip(".") if "#" in spec else text  # "#.3g": 1.00, 0.999, 463 (not "463.")


def _parts(tag: str) -> list[str]:
    """A tag's fields: FILE, WHAT, FILTERS, FORMAT (a colon between spaces separates)."""
    return [p.strip() for p in re.split(r"\s:(?=\s|$)", tag)]


def resolve(tag: str) -> str:
    """The text a tag stands for."""
    parts = _parts(tag)
    if parts == ["parameters"]:
        return markdown_table()
    if len(parts) < 2:
        raise DocError(f"{{{{{tag}}}}}: give FILE : WHAT [: FILTERS [: FORMAT]]")
    name, what = parts[0], parts[1]
    filters = parts[2] if len(parts) > 2 else ""
    spec = parts[3] if len(parts) > 3 else ""
    try:
        if not (FIGURES / name).is_file():
            raise DocError(f"figures/{name} does not exist (run its script)")
        if name.endswith(".json"):
            value = _json(name)
            for key in what.split("."):
                value = value[int(key)] if isinstance(value, list) else value[key]
            return _format(value, spec)
        rows = _rows(name)
        for pair in shlex.split(filters):
            column, _, wanted = pair.partition("=")
            rows = [r for r in rows if _matches(r, column, wanted)]
        return _aggregate(rows, what, spec)
    except (KeyError, IndexError) as error:
        raise DocError(f"{{{{{tag}}}}}: no {error}") from None
    except DocError as error:
        raise DocError(f"{{{{{tag}}}}}: {error}") from None


def _aggregate(rows: list[dict], what: str, spec: str) -> str:
    if what == "count":
        return str(len(rows))
    if not rows:
        raise DocError("no row matches the filters")
    ranked = re.fullmatch(r"arg(min|max)\((\w[\w.]*),\s*(\w[\w.]*)\)", what)
    if ranked is not None:
        extreme, column, key = ranked.groups()
        values = [_number(r[column]) for r in rows]
        if None in values:
            raise DocError(f"column {column!r} is not numeric in every row")
        pick = (min if extreme == "min" else max)(range(len(rows)), key=values.__getitem__)
        return _format(rows[pick][key], spec)
    call = re.fullmatch(r"(\w+)\((\w[\w.]*)\)", what)
    if call is None:
        if len(rows) != 1:
            raise DocError(f"{len(rows)} rows match; narrow the filters or aggregate")
        if what not in rows[0]:
            raise DocError(f"no column {what!r}")
        return _format(rows[0][what], spec)
    function, column = call.groups()
    if function == "list":  # the selected rows' values, in file order, distinct
        return ", ".join(dict.fromkeys(_format(r[column], spec) for r in rows))
    values = [_number(r[column]) for r in rows]
    if None in values:
        raise DocError(f"column {column!r} is not numeric in every row")
    if function == "range":
        return f"{_format(min(values), spec)}–{_format(max(values), spec)}"
    if function not in AGGREGATES:
        raise DocError(f"unknown aggregate {function!r}; use min, max, mean, median, sum, "
                       "range, count")
    return _format(AGGREGATES[function](values), spec)


def render(text: str, template: str = "") -> str:
    """A template with every tag replaced by its value, marked where its run is stale (and
    a first line saying the file is generated)."""
    note = (f"<!-- generated from docs/src/{template} by python -m mi_opacorr.docgen: edit "
            "the template, not this file -->\n" if template else "")
    marked = []

    def value(match) -> str:
        tag = match.group(1)
        stale = _from_stale_run(tag)
        marked.append(stale)
        return resolve(tag) + (STALE_MARK if stale else "")

    body = TAG.sub(value, text)
    return note + body + (STALE_NOTE if any(marked) else "")


def sidecar_of(name: str) -> Path | None:
    """The JSON sidecar of the run that wrote ``figures/name``: its own, else the one whose
    name is the longest prefix of it (at a ``_``); None where there is none."""
    stem = name.rsplit(".", 1)[0]
    while stem:
        if (FIGURES / f"{stem}.json").is_file():
            return FIGURES / f"{stem}.json"
        stem = stem.rpartition("_")[0]
    return None


@cache
def _changed(sidecar: Path) -> tuple[str, ...]:
    record = json.loads(sidecar.read_text(encoding="utf-8")).get("provenance")
    return tuple(provenance.changed(record))


def _from_stale_run(tag: str) -> bool:
    """Whether a tag quotes a result of a run whose code has changed since (not the run's
    machine, nor the parameter table)."""
    parts = _parts(tag)
    if len(parts) < 2 or (parts[0].endswith(".json") and parts[1].startswith("machine.")):
        return False
    sidecar = sidecar_of(parts[0])
    return sidecar is not None and bool(_changed(sidecar))


def build(check: bool = False) -> list[Path]:
    """Write (or with ``check``, only compare) every generated file; the stale ones."""
    stale = []
    for template, target in outputs().items():
        text = render(template.read_text(encoding="utf-8"), template.name)
        if not target.exists() or target.read_text(encoding="utf-8") != text:
            stale.append(target)
            if not check:
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_text(text, encoding="utf-8")
    return stale


def stale_runs() -> dict[str, list[str]]:
    """Figures the documents quote whose producing code changed after their run (or that
    predate the records): JSON sidecar name -> the changed files."""
    names = r"\{\{\s*([\w.-]+\.(?:csv|json))\s*:"
    quoted = {name for template in outputs()
              for name in re.findall(names, template.read_text(encoding="utf-8"))}
    out = {}
    for sidecar in sorted({sidecar_of(name) for name in quoted} - {None}):
        changed = _changed(sidecar)
        if changed:
            out[sidecar.name] = list(changed)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--stale" in argv:  # the runs to redo: their numbers predate their code
        for name, changed in stale_runs().items():
            print(f"{name}: {', '.join(changed)}")
        return 0
    check = "--check" in argv
    try:
        stale = build(check=check)
    except DocError as error:
        print(f"docgen: {error}", file=sys.stderr)
        return 2
    for path in stale:
        print(f"{'stale' if check else 'wrote'}: {path.relative_to(ROOT)}")
    return 1 if check and stale else 0


if __name__ == "__main__":  # python -m mi_opacorr.docgen [--check | --stale]
    sys.exit(main())
