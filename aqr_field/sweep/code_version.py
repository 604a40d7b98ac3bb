"""Which code a trial ran on: a hash of aqr_field's sources, the package version, git state.

A sweep's result is only comparable with results made by the same code, so every
trial's ``result.json`` records ``code_version()`` and a resumed sweep compares it
with its own. The comparison key is ``sources``, the SHA-256 of every ``.py`` file
under the installed ``aqr_field`` package (relative path and bytes, in sorted order):
it is defined with or without git, and a commit that changes only docs or tests does not
make finished trials stale. ``commit`` and ``dirty`` (uncommitted changes to the
package's sources) are added when the package lives in a git work tree, to find the
code again.
"""

from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path
from typing import Any

from aqr_field import __version__

__all__ = ["code_version", "describe", "sources_hash"]

_PACKAGE = Path(__file__).resolve().parents[1]


def sources_hash(package: Path = _PACKAGE) -> str:
    """SHA-256 (hex) over the package's ``.py`` files, path and content, sorted by path."""
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        rel = path.relative_to(package).as_posix()
        digest.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def _git(package: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(package), *args], capture_output=True,
                              text=True, timeout=20, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def code_version(package: Path = _PACKAGE) -> dict[str, Any]:
    """``{"package", "sources"[, "commit", "dirty"]}`` of the code running this process."""
    out: dict[str, Any] = {"package": __version__, "sources": sources_hash(package)}
    commit = _git(package, "rev-parse", "HEAD")
    if commit:
        status = _git(package, "status", "--porcelain", "--", ".")
        out["commit"] = commit
        out["dirty"] = bool(status)
    return out


def describe(version: dict[str, Any] | None) -> str:
    """One phrase for a line of output: ``sources 1a2b3c4d5e6f (commit 0123abcd, clean)``."""
    if not version or not version.get("sources"):
        return "an unrecorded code version"
    text = f"sources {str(version['sources'])[:12]}"
    if version.get("commit"):
        state = "dirty" if version.get("dirty") else "clean"
        text += f" (commit {str(version['commit'])[:8]}, {state})"
    else:
        text += f" (aqr-field {version.get('package', '?')}, not in git)"
    return text
