"""Re-derive every number of docs/results.md from the committed files under docs/results/.

    python benchmarks/check_results.py            # exit 0: every number matches; 1: one line each
    python benchmarks/check_results.py --tables   # each checked study's table, as it should read

Each study (a ``## N.`` section of ``docs/results.md``) keeps its sweep's ``trials.csv``
(one row per trial: its axis labels, every metric, the code version it ran on) and
``summary.md`` in ``docs/results/<study>/``. Checked, per study in ``STUDIES``:

- ``summary.md`` is what ``aqr_field.sweep.results`` makes of ``trials.csv`` with the
  study's sweep file (byte for byte), so the two committed files agree;
- every trial ran on one clean code version, and the section's ``Code:`` line names its
  sources hash and commit;
- the section's table is the groups' mean +- sd (population sd) of ``trials.csv``, cell by
  cell, in the document's own formats;
- every result the prose quotes is a phrase re-made from ``trials.csv`` (``claims``).

A section that says ``Not yet re-derived`` is listed as unchecked (``--strict``: a
failure); any other section without a study here is a failure. Nothing is re-run: this
is seconds, and CI runs it (``tests/test_check_results.py``).
"""

from __future__ import annotations

import argparse
import csv
import math
import re
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aqr_field.sweep.results import write_tables
from aqr_field.sweep.runner import TrialResult
from aqr_field.sweep.spec import SweepSpec, Trial, load_sweep

ROOT = Path(__file__).resolve().parents[1]
RESULTS_MD = ROOT / "docs" / "results.md"
NOT_YET = "Not yet re-derived"

Stat = tuple[float, float]  # mean, population sd over a group's trials
Stats = dict[str, dict[str, Stat]]  # group label -> metric -> (mean, sd)


def f2(m: float, s: float) -> str:
    return f"{m:.2f} ± {s:.2f}"


def f3(m: float, s: float) -> str:
    return f"{m:.3f} ± {s:.3f}"


def pct(m: float, s: float) -> str:
    return f"{100 * m:.1f} % ± {100 * s:.1f}"


def f2_or_zero(m: float, s: float) -> str:
    return "0" if m == 0 and s == 0 else f2(m, s)


def sig3(m: float, s: float) -> str:
    """Three significant digits, the sd to the same decimals: ``0.678 ± 0.022``, ``150 ± 16``."""
    decimals = max(0, 2 - math.floor(math.log10(abs(m)))) if m else 2
    return f"{m:.{decimals}f} ± {s:.{decimals}f}"


def count(m: float) -> str:
    """A mean count: ``0``, ``1``, ``0.17``."""
    return f"{m:.2f}".rstrip("0").rstrip(".")


@dataclass(frozen=True)
class Column:
    header: str  # the table's header cell in docs/results.md
    metric: str  # the trials.csv column
    cell: Callable[[float, float], str]  # (mean, sd) -> the table's cell
    ratio: bool = False  # the cell ends with "(xR)": the group mean over the baseline's


@dataclass(frozen=True)
class Study:
    section: str  # the start of its "## " heading
    folder: str  # under docs/results/
    sweep: str  # its sweep file under sweeps/
    columns: tuple[Column, ...]
    claims: Callable[[SweepSpec, Stats, list[dict[str, str]]], list[str]]  # the prose's
    row_names: tuple[tuple[str, str], ...] = ()  # group label -> the table's row name


def _field_memory_claims(spec: SweepSpec, st: Stats, rows: list[dict[str, str]]) -> list[str]:
    def m(group: str, metric: str) -> float:
        return st[group][metric][0]

    share = {g: 100 * m(g, "prior_positive_share") for g in st}
    ratio = {g: m(g, "audc_ratio_value-coverage") for g in st}
    found = {}
    for field in sorted({r["field"] for r in rows}):
        sel = [float(r["training_foci"]) for r in rows
               if r["field"] == field and r["prior"] == "history"]
        found[field] = count(float(np.mean(sel)))
    foci_b = np.array(spec.grid["field"]["B"]["field_foci"])[:, :2]
    gap_b = min(float(np.hypot(*(a - b))) for i, a in enumerate(foci_b) for b in foci_b[i + 1:])
    fields = len({r["field"] for r in rows})
    seeds = len({r["seed"] for r in rows})
    return [
        f"field A's flights into {found['A']} foci and field B's into {found['B']}",
        f"two of its true foci, {gap_b:.0f} m apart",
        f"scout only, {spec.params['episodes']:,} episodes, the demo field",
        f"over {spec.params['held_out']} held-out fields",
        f"{'Two' if fields == 2 else fields} fields x {seeds} seeds per prior",
        f"the oracle's share sd, {100 * st['oracle']['prior_positive_share'][1]:.2f} %",
        f"holds {share['history'] / share['fresh']:.1f}x the positives of the fresh table's "
        f"({share['history']:.1f} % vs {share['fresh']:.1f} %",
        f"a table trained on the true foci ({share['oracle']:.1f} %)",
        f"{count(m('history', 'prior_corner_cells'))} of 5 within two cells, against "
        f"{count(m('fresh', 'prior_corner_cells'))}",
        f"enrichment {m('history', 'prior_enrichment'):.1f}x chance",
        f"{ratio['fresh']:.2f}x the lawnmower's fresh, {ratio['history']:.2f}x with history, "
        f"{ratio['oracle']:.2f}x with the true foci",
    ]


def _ablation_claims(spec: SweepSpec, st: Stats, rows: list[dict[str, str]]) -> list[str]:
    aqr = {g: sig3(*st[g]["converged_mean_aqr"]) for g in st}
    base = st["scout-only"]["converged_positives_framed"][0]
    framed = [st[g]["converged_positives_framed"][0] / base for g in ("+DQN", "+ICM", "+AQR")]
    seeds = len({r["seed"] for r in rows})
    return [
        f"{seeds} seeds, {spec.params['episodes']} episodes",
        f"({aqr['+AQR']} against {aqr['scout-only']})",
        f"frames {min(framed):.2f}-{max(framed):.2f}x the new positives random capture does",
    ]


STUDIES = (
    Study(
        section="## 2. The field's memory",
        folder="field_memory",
        sweep="field_memory.yaml",
        columns=(
            Column("positive share in top-5", "prior_positive_share", pct),
            Column("enrichment", "prior_enrichment", f2),
            Column("corner cells of 5", "prior_corner_cells", f2_or_zero),
            Column("true foci whose cell is top-5", "prior_foci_found",  # a fraction of 3
                   lambda m, s: f"{count(3 * m)} of 3"),
            Column("AUDC value-coverage", "audc_value-coverage", f3),
            Column("AUDC lawnmower", "audc_lawnmower", f3),
            Column("ratio", "audc_ratio_value-coverage", f2),
        ),
        claims=_field_memory_claims,
    ),
    Study(
        section="## 4. The ablation",
        folder="ablation",
        sweep="ablation.yaml",
        columns=(
            Column("converged mean capture AQR", "converged_mean_aqr", sig3, ratio=True),
            Column("new positives framed / ep", "converged_positives_framed", sig3,
                   ratio=True),
            Column("frames with a positive / ep", "converged_dataset_yield", sig3),
            Column("detection rate", "converged_detection_rate", sig3),
        ),
        claims=_ablation_claims,
        row_names=(("scout-only", "scout only"), ("+DQN", "+ DQN"), ("+ICM", "+ ICM"),
                   ("+AQR", "+ AQR")),
    ),
)


def sections(text: str) -> dict[str, str]:
    """``## `` heading -> its text, up to the next ``## ``."""
    parts = re.split(r"^(## .*)$", text, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def md_tables(text: str) -> list[list[list[str]]]:
    """Every markdown table of ``text``: rows of cells, the separator row dropped."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(re.fullmatch(r"-+", c) for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def read_trials(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _results(spec, rows: list[dict[str, str]]) -> list[TrialResult]:
    """trials.csv rows as the runner's results (what write_tables was given)."""
    axes, out = spec.axes(), []
    fixed = {"trial", "seconds", "code_sources", "code_commit", "code_dirty", *axes}
    for r in rows:
        metrics = {k: float(v) for k, v in r.items() if k not in fixed and v != ""}
        code = {"sources": r["code_sources"]}
        if r["code_commit"]:
            code.update(commit=r["code_commit"], dirty=r["code_dirty"] == "True")
        trial = Trial(r["trial"], {a: r[a] for a in axes}, {})
        out.append(TrialResult(trial, metrics, float(r["seconds"]), True, code))
    return out


def group_stats(spec, rows: list[dict[str, str]], metrics: list[str]) -> Stats:
    axes = spec.group_axes()
    st: Stats = {}
    for r in rows:
        label = r[axes[0]] if len(axes) == 1 else ",".join(f"{a}={r[a]}" for a in axes)
        st.setdefault(label, {})
    for label in st:
        sel = [r for r in rows if (r[axes[0]] if len(axes) == 1 else
                                   ",".join(f"{a}={r[a]}" for a in axes)) == label]
        for metric in metrics:
            v = np.array([float(r[metric]) for r in sel], float)
            st[label][metric] = (float(v.mean()), float(v.std()))
    return st


def _cell(column: Column, spec: SweepSpec, st: Stats, group: str) -> str:
    mean, sd = st[group][column.metric]
    text = column.cell(mean, sd)
    if column.ratio:
        base = spec.report.baseline
        text += " (x1)" if group == base else f" (x{mean / st[base][column.metric][0]:.2f})"
    return text


def expected_table(study: Study, spec: SweepSpec, st: Stats) -> list[list[str]]:
    names = dict(study.row_names)
    head = [spec.group_axes()[0], *(c.header for c in study.columns)]
    return [head] + [[names.get(g, g), *(_cell(c, spec, st, g) for c in study.columns)]
                     for g in st]


def check_study(study: Study, body: str, root: Path = ROOT) -> list[str]:
    where = f"results.md {study.section!r}"
    folder = root / "docs" / "results" / study.folder
    trials_csv, summary_md = folder / "trials.csv", folder / "summary.md"
    for path in (trials_csv, summary_md):
        if not path.is_file():
            return [f"{where}: {path.relative_to(root)} is not committed"]
    spec = load_sweep(root / "sweeps" / study.sweep)
    rows = read_trials(trials_csv)
    drift = []

    # summary.md is trials.csv's own summary
    with tempfile.TemporaryDirectory() as tmp:
        write_tables(spec, _results(spec, rows), Path(tmp))
        if (Path(tmp) / "trials.csv").read_bytes() != trials_csv.read_bytes():
            drift.append(f"{trials_csv.relative_to(root)}: not as the sweep writes it "
                         "(columns or number format changed by hand?)")
        if (Path(tmp) / "summary.md").read_text() != summary_md.read_text():
            drift.append(f"{summary_md.relative_to(root)}: is not the summary of trials.csv")

    # one clean code version, named by the section
    versions = {(r["code_sources"], r["code_commit"], r["code_dirty"]) for r in rows}
    if len(versions) != 1:
        drift.append(f"{where}: trials.csv holds {len(versions)} code versions, not one")
    else:
        sources, commit, dirty = versions.pop()
        if dirty != "False":
            drift.append(f"{where}: its trials ran on uncommitted sources (code_dirty {dirty})")
        code_line = next((ln for ln in body.splitlines() if ln.startswith("Code:")), "")
        for part in (f"sources `{sources[:12]}`", f"commit `{commit[:7]}`"):
            if part not in code_line:
                drift.append(f"{where}: its 'Code:' line does not name {part}")

    # the table, cell by cell
    st = group_stats(spec, rows, [c.metric for c in study.columns])
    want = expected_table(study, spec, st)
    got = next((t for t in md_tables(body) if t and t[0][0] == want[0][0]), None)
    if got is None:
        drift.append(f"{where}: no table with a {want[0][0]!r} column")
    else:
        if got[0] != want[0]:
            drift.append(f"{where}: table header {got[0]}, expected {want[0]}")
        got_rows = {r[0]: r for r in got[1:]}
        if set(got_rows) != {r[0] for r in want[1:]}:
            drift.append(f"{where}: table rows {sorted(got_rows)}, trials.csv has "
                         f"{sorted(r[0] for r in want[1:])}")
        for row in want[1:]:
            have = got_rows.get(row[0])
            for name, a, b in zip(want[0][1:], (have or [])[1:], row[1:], strict=False):
                if a != b:
                    drift.append(f"{where}: {row[0]} / {name}: results.md {a!r}, "
                                 f"trials.csv gives {b!r}")

    # the prose's numbers
    flat = " ".join(body.split())
    for phrase in study.claims(spec, st, rows):
        if phrase not in flat:
            drift.append(f"{where}: the prose should say {phrase!r} (re-derived from "
                         "trials.csv)")
    return drift


def check(text: str, root: Path = ROOT, strict: bool = False) -> tuple[list[str], list[str]]:
    """(drift lines, unchecked sections) of a results.md text."""
    drift, unchecked = [], []
    by_heading = sections(text)
    for heading, body in by_heading.items():
        study = next((s for s in STUDIES if heading.startswith(s.section)), None)
        if study is not None:
            drift += check_study(study, body, root)
        elif NOT_YET in body:
            unchecked.append(heading)
            if strict:
                drift.append(f"results.md {heading!r}: {NOT_YET} (--strict)")
        elif re.search(r"\d\.\d", body):
            drift.append(f"results.md {heading!r}: numbers with no committed study files "
                         f"(add it to STUDIES, or say '{NOT_YET}')")
    for study in STUDIES:
        if not any(h.startswith(study.section) for h in by_heading):
            drift.append(f"results.md: no section {study.section!r}")
    return drift, unchecked


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=RESULTS_MD, help="the document to check")
    ap.add_argument("--strict", action="store_true",
                    help=f"a section marked '{NOT_YET}' fails too")
    ap.add_argument("--tables", action="store_true",
                    help="print each study's table as trials.csv makes it, and exit")
    args = ap.parse_args(argv)
    if args.tables:
        for study in STUDIES:
            spec = load_sweep(ROOT / "sweeps" / study.sweep)
            rows = read_trials(ROOT / "docs" / "results" / study.folder / "trials.csv")
            table = expected_table(study, spec, group_stats(spec, rows,
                                                            [c.metric for c in study.columns]))
            print(study.section)
            print("| " + " | ".join(table[0]) + " |")
            print("|" + "---|" * len(table[0]))
            for row in table[1:]:
                print("| " + " | ".join(row) + " |")
        return 0
    drift, unchecked = check(args.results.read_text(encoding="utf-8"), strict=args.strict)
    for line in drift:
        print(line)
    for heading in unchecked:
        print(f"unchecked: {heading!r} ({NOT_YET.lower()})")
    if not drift:
        folders = ", ".join(f"docs/results/{s.folder}/" for s in STUDIES)
        print(f"results.md: every number of the checked sections re-derived from {folders}")
    return 1 if drift else 0


if __name__ == "__main__":
    sys.exit(main())
