"""Where a figure's numbers come from: the code that produced them, recorded with the run.

Every JSON sidecar (:func:`mi_opacorr.outputs.write_sidecar`) records :func:`record`: the git
revision of the checkout (and whether it had uncommitted changes) and a content hash of the
script and of every ``mi_opacorr`` module the run had imported. :func:`changed` compares a
record with the files as they are now: ``python -m mi_opacorr.docgen --stale`` lists the
figures whose producing code changed after their run (or that predate the record), the runs
to redo before their numbers describe the code.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(__file__).resolve().parent


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def code_files() -> list[Path]:
    """The running script (if it is one of the repository's) and the package's loaded
    modules."""
    files = set()
    script = Path(sys.argv[0]).resolve() if sys.argv and sys.argv[0] else None
    if script is not None and script.is_file() and ROOT in script.parents:
        files.add(script)
    for module in list(sys.modules.values()):
        name = getattr(module, "__file__", None)
        if name and Path(name).resolve().is_relative_to(PACKAGE):
            files.add(Path(name).resolve())
    return sorted(files)


def record() -> dict:
    """The run's code: git revision, uncommitted changes, a hash per file."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"revision": _git("rev-parse", "HEAD"),
            "uncommitted_changes": bool(status) if status is not None else None,
            "files": {str(f.relative_to(ROOT)): file_hash(f) for f in code_files()}}


def changed(recorded: dict | None) -> list[str]:
    """The recorded files whose content differs now (or that are gone); ``["(no record)"]``
    for a sidecar written before records were kept."""
    if not recorded or "files" not in recorded:
        return ["(no record)"]
    out = []
    for name, digest in recorded["files"].items():
        path = ROOT / name
        if not path.is_file() or file_hash(path) != digest:
            out.append(name)
    return out
