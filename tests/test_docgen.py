"""The README and docs/ hold no number their data does not: the generated files are what the
templates give from today's figures/ (so a rerun script or a hand edit shows up here), and
every decimal number written into a template by hand, in a paragraph or table row that names
a figures/ file, is a value of that file (or of its JSON sidecar) at the printed precision."""

from __future__ import annotations

import csv
import math
import re

import pytest

from mi_opacorr import docgen

#: Numbers the docs quote from Lee & Newman's paper itself (Fig 7, Table 1, Sec 4.4).
PAPER_NUMBERS = {"0.1200", "0.0895", "0.0894", "1.85", "0.0031", "0.012", "0.09"}

CITED = re.compile(r"\b([\w-]+)\.(?:\{[\w,]+\}|csv|json|png)")
NUMBER = re.compile(r"(?<![\w.^])[-+−]?\d+\.\d+(?:e[-+−]?\d+)?(?![\w.]*\d)|"
                    r"(?<![\w.^])\d+e[-+−]\d+(?![\w.])")
EXEMPT = "<!-- numbers: not from figures"  # a block marked so is not checked (say why)


def test_generated_files_are_up_to_date():
    stale = docgen.build(check=True)
    assert not stale, ("stale generated docs (rerun python -m mi_opacorr.docgen): "
                       + ", ".join(str(p.relative_to(docgen.ROOT)) for p in stale))


def test_a_tag_that_matches_nothing_is_one_clear_error():
    with pytest.raises(docgen.DocError, match="no row matches"):
        docgen.resolve("kernel_sizes.csv : operations : mode=nonexistent")
    with pytest.raises(docgen.DocError, match="rows match"):
        docgen.resolve("kernel_sizes.csv : operations : mode=none")
    with pytest.raises(docgen.DocError, match="does not exist"):
        docgen.resolve("missing.csv : x")


def test_tags_read_the_values_and_aggregates():
    rows = list(csv.DictReader(open(docgen.FIGURES / "kernel_sizes.csv")))
    none5 = [r for r in rows if r["mode"] == "none" and r["oversampling"] == "5"
             and r["termination_threshold"] == "0.99"]
    assert docgen.resolve("kernel_sizes.csv : operations : mode=none oversampling=5 "
                          "termination_threshold=0.99") == none5[0]["operations"]
    ops = [int(r["operations"]) for r in rows]
    assert docgen.resolve("kernel_sizes.csv : range(operations) : : .0f") == \
        f"{min(ops)}–{max(ops)}"
    assert docgen.resolve("kernel_sizes.csv : list(mode) : oversampling=1") == \
        ", ".join(dict.fromkeys(r["mode"] for r in rows if r["oversampling"] == "1"))
    assert docgen.resolve("kernel_sizes.csv : count") == str(len(rows))
    assert docgen.resolve("kernel_sizes.csv : sum(operations) : oversampling=1 : .0f") == \
        f"{sum(int(r['operations']) for r in rows if r['oversampling'] == '1')}"
    smallest = min(rows, key=lambda r: int(r["operations"]))
    largest = max(rows, key=lambda r: int(r["operations"]))
    assert docgen.resolve("kernel_sizes.csv : argmin(operations, mode)") == smallest["mode"]
    assert docgen.resolve("kernel_sizes.csv : argmax(operations, oversampling)") == \
        largest["oversampling"]


def blocks(text: str) -> list[tuple[str, str]]:
    """Paragraphs, list items and table rows (a table row keeps its table's caption: the
    paragraph before it), each as it is and without its code spans (whose numbers are
    commands and names, not results)."""
    text = re.sub(r"```.*?```", "", text, flags=re.DOTALL)
    out = []
    for paragraph in re.split(r"\n\s*\n", text):
        lines = paragraph.splitlines()
        if lines and all(line.lstrip().startswith("|") for line in lines):
            caption = out[-1] if out else ""
            out += [f"{caption}\n{line}" for line in lines if not set(line) <= set("|-: ")]
        else:
            out += re.split(r"\n(?=\s*[-*] )", paragraph)
    return [(b, re.sub(r"`[^`]*`", "", b)) for b in out]


def values_of(stem: str) -> list[float]:
    """Every number in figures/<stem>.csv and its sidecar .json."""
    out = []
    for path in (docgen.FIGURES / f"{stem}.csv", docgen.FIGURES / f"{stem}.json"):
        if not path.exists():
            continue
        text = path.read_text(encoding="utf-8")
        cells = (re.findall(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text) if path.suffix == ".json"
                 else [c for row in csv.reader(text.splitlines()) for c in row])
        for cell in cells:
            for part in cell.split():
                try:
                    out.append(float(part))
                except ValueError:
                    pass
    return out


def matches(quoted: str, values: list[float]) -> bool:
    """``quoted`` is one of ``values`` written at its precision (or a percentage of it)."""
    text = quoted.replace("−", "-").lstrip("+")
    number = float(text)
    if "e" in text:
        mantissa, exponent = text.split("e")
        decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
        half = 0.5 * 10.0 ** (int(exponent) - decimals)
    else:
        half = 0.5 * 10.0 ** -len(text.split(".")[1])
    for v in values:
        for candidate in (v, abs(v), 100.0 * v, 1e3 * v, 1e-3 * v):  # also % and ms <-> s
            if math.isfinite(candidate) and abs(candidate - number) <= half * (1 + 1e-9):
                return True
    return False


def test_every_quoted_number_is_in_the_data_it_names():
    """Numbers written into the templates by hand (tags are read from the data by
    construction, aggregates included) must be values of the files their block names."""
    bad = []
    for template in docgen.outputs():
        text = docgen.TAG.sub("(tag)", template.read_text(encoding="utf-8"))
        for block, prose in blocks(text):
            if EXEMPT in block:
                continue
            stems = {m for m in CITED.findall(block) if (docgen.FIGURES / f"{m}.csv").exists()
                     or (docgen.FIGURES / f"{m}.json").exists()}
            if not stems:
                continue
            values = [v for s in stems for v in values_of(s)]
            for quoted in NUMBER.findall(prose):
                if quoted.lstrip("+") in PAPER_NUMBERS or matches(quoted, values):
                    continue
                bad.append(f"{template.relative_to(docgen.ROOT)}: {quoted} not in "
                           f"{', '.join(sorted(stems))}: {block.strip()[:90]!r}")
    assert not bad, f"{len(bad)} quoted numbers not in their data:\n" + "\n".join(bad)


def test_the_readme_is_short():
    assert len((docgen.ROOT / "README.md").read_text(encoding="utf-8").splitlines()) <= 200
