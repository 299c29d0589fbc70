"""Where a figure's numbers come from: the code that produced them, recorded with the run.

Every JSON sidecar (:func:`mi_opacorr.outputs.write_sidecar`) records :func:`record`: the git
revision of the checkout (and whether it had uncommitted changes) and, for the script, every
``mi_opacorr`` module and every sibling script the run had imported, a hash of its bytes
and one of its code (:func:`code_hash`: the syntax tree without docstrings, so an edited
comment or docstring changes no number). :func:`changed` compares a record with the files
as they are now (by their code where the record has it): ``python -m mi_opacorr.docgen
--stale`` lists the figures whose producing code changed after their run (or that predate
the record), the runs to redo before their numbers describe the code.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(__file__).resolve().parent
#: The benchmark scripts: a script's run hashes the sibling scripts it imports too (the
#: planner benchmarks build their scenes through bench_planner's and bench_user_path's).
SCRIPTS = ROOT / "scripts"


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def code_hash(path: Path) -> str:
    """A hash of a Python file's code: its syntax tree without line numbers, comments or
    docstrings (the hash of its bytes where it does not parse); parsed once per content
    (docgen compares ~70 records of ~40 files each: 30 s parsed each time)."""
    return _code_hash(path.read_bytes())


@functools.lru_cache(maxsize=1024)
def _code_hash(source: bytes) -> str:
    """:func:`code_hash` of a file holding ``source``."""
    try:
        tree = ast.parse(source)
    except (SyntaxError, ValueError):
        return hashlib.sha256(source).hexdigest()[:16]
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
                and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.dump(tree).encode()).hexdigest()[:16]


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_files() -> list[Path]:
    """The running script (if it is one of the repository's), the package's loaded
    modules and the loaded sibling scripts (:data:`SCRIPTS`)."""
    files = set()
    script = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    if script is not None and script.is_file() and ROOT in script.parents:
        files.add(script)
    for module in list(sys.modules.values()):
        name = getattr(module, "__file__", None)
        path = Path(name).resolve() if name else None
        if path is not None and (path.is_relative_to(PACKAGE) or path.is_relative_to(SCRIPTS)):
            files.add(path)
    return sorted(files)


def record() -> dict:
    """The run's code: git revision, uncommitted changes, a hash per file."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    files = code_files()
    return {"revision": _git("rev-parse", "HEAD"),
            "uncommitted_changes": bool(status) if status is not None else None,
            "files": {str(f.relative_to(ROOT)): file_hash(f) for f in files},
            "code": {str(f.relative_to(ROOT)): code_hash(f) for f in files}}


def changed(recorded: dict | None) -> list[str]:
    """The recorded files whose code differs now (their bytes, for a record without code
    hashes), or that are gone; ``["(no record)"]`` for a sidecar written before records were
    kept."""
    if not recorded or "files" not in recorded:
        return ["(no record)"]
    by_code = "code" in recorded
    out = []
    for name, digest in recorded["code" if by_code else "files"].items():
        path = ROOT / name
        if not path.is_file() or (code_hash if by_code else file_hash)(path) != digest:
            out.append(name)
    return out
