"""``benchmarks/check_results.py``: docs/results.md's numbers against the committed study files.

The real document and files pass; a number changed in the document, a trial changed in
``trials.csv`` and a section with numbers but no files each fail, naming what drifted.
"""

from __future__ import annotations

import csv
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "check_results.py"


@pytest.fixture(scope="module")
def checker():
    spec = importlib.util.spec_from_file_location("check_results", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules[spec.name]


@pytest.fixture
def copy(tmp_path):
    """A copy of what the checker reads: the document, the study files, the sweep files."""
    for part in ("docs", "sweeps"):
        shutil.copytree(ROOT / part, tmp_path / part)
    return tmp_path


def test_the_committed_results_pass():
    done = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True,
                          check=False, cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "re-derived from docs/results/field_memory/" in done.stdout


def _field_memory_row(text: str, prior: str) -> str:
    return next(ln for ln in text.splitlines() if ln.startswith(f"| {prior} | "))


def test_a_changed_table_cell_is_named(checker, copy):
    text = (copy / "docs" / "results.md").read_text()
    row = _field_memory_row(text, "history")
    cells = row.split(" | ")
    cells[2] = "9.99 ± 0.01"  # enrichment
    drift, _ = checker.check(text.replace(row, " | ".join(cells)), root=copy)
    assert len(drift) == 1
    assert "history / enrichment: results.md '9.99 ± 0.01', trials.csv gives" in drift[0]


def test_a_changed_trial_fails_both_its_summary_and_the_document(checker, copy):
    path = copy / "docs" / "results" / "field_memory" / "trials.csv"
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    rows[0]["audc_lawnmower"] = str(float(rows[0]["audc_lawnmower"]) + 0.5)  # one trial's
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    drift, _ = checker.check((copy / "docs" / "results.md").read_text(), root=copy)
    assert any("summary.md: is not the summary of trials.csv" in d for d in drift)
    assert any("/ AUDC lawnmower: results.md" in d for d in drift)


def test_a_changed_prose_number_fails(checker, copy):
    text = (copy / "docs" / "results.md").read_text()
    claim = next(c for c in checker._field_memory_claims(*_stats(checker, copy))
                 if c.startswith("enrichment "))
    flat = " ".join(text.split())
    assert claim in flat
    # the claim's number, one digit off, wherever the document wraps it
    number = claim.split()[1]
    wrong = text.replace(f"enrichment {number}", "enrichment 9.9")
    drift, _ = checker.check(wrong, root=copy)
    assert drift == [f"results.md \"## 2. The field's memory\": the prose should say "
                     f"{claim!r} (re-derived from trials.csv)"]


def _stats(checker, copy):
    spec = checker.load_sweep(copy / "sweeps" / "field_memory.yaml")
    rows = checker.read_trials(copy / "docs" / "results" / "field_memory" / "trials.csv")
    study = checker.STUDIES[0]
    return spec, checker.group_stats(spec, rows, [c.metric for c in study.columns]), rows


def test_numbers_without_files_or_the_marker_fail(checker, copy):
    text = (copy / "docs" / "results.md").read_text() + "\n## 9. A new study\n\n0.42 ± 0.01\n"
    drift, unchecked = checker.check(text, root=copy)
    assert drift == ["results.md '## 9. A new study': numbers with no committed study files "
                     "(add it to STUDIES, or say 'Not yet re-derived')"]
    drift, unchecked = checker.check(text.replace("0.42", "Not yet re-derived. 0.42"),
                                     root=copy, strict=False)
    assert drift == [] and "## 9. A new study" in unchecked
