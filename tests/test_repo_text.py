"""The project's own text files: a merge left unresolved must not land (it once did, in docs)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".md", ".py", ".yaml", ".yml", ".toml", ".cfg", ".txt", ".sh", ".patch"}
SKIPPED_DIRS = {".git", ".venv", "node_modules", "__pycache__", "build", "dist"}
CONFLICT_MARKER = re.compile(r"^(<{7} |>{7} |={7}$)", re.MULTILINE)


def _project_text_files() -> list[Path]:
    files = []
    for path in ROOT.rglob("*"):
        rel = path.relative_to(ROOT).parts
        if any(part in SKIPPED_DIRS or part.endswith(".egg-info") for part in rel):
            continue
        if path.is_file() and (path.suffix in TEXT_SUFFIXES or path.name == "run"):
            files.append(path)
    return files


def test_the_walk_sees_the_docs_and_the_code():
    names = {p.relative_to(ROOT).as_posix() for p in _project_text_files()}
    assert {"README.md", "docs/ARCHITECTURE.md", "aqr_field/mission.py"} <= names


def test_no_file_holds_a_merge_conflict_marker():
    found = []
    for path in _project_text_files():
        for match in CONFLICT_MARKER.finditer(path.read_text(errors="replace")):
            line = path.read_text(errors="replace").count("\n", 0, match.start()) + 1
            found.append(f"{path.relative_to(ROOT)}:{line}")
    assert not found, f"unresolved merge: {found}"
