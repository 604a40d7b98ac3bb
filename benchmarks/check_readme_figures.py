"""Re-run the README's deterministic figures and diff them against the README.

    python benchmarks/check_readme_figures.py              # the demo flight (~30 s)
    python benchmarks/check_readme_figures.py --training   # + Table II and the package (~5 min)
    python benchmarks/check_readme_figures.py --estimates  # + check vs flown (5 flights, ~5 min)

Checked by default: the demo flight's summary block (detection rate, frames, mean AQRs,
orbits, each vehicle's line, faults, simulated time) and the prose figure of the demo's
mean capture AQR. With ``--training``: the Table II phase rows (``bench_phases.py``'s
3,030-episode seed-0 run), and that ``policies/demo.aqrpkg``'s recorded training and
packaging commands reproduce its Q-table and capture network byte for byte. With
``--estimates``: every row of the ``check`` estimate-vs-flown table
(``bench_check_estimate.py``). Wall times
and speed-ups are not checked: they depend on the machine and its load.

Exit status 0 when every figure matches, 1 with one ``README: ...`` line per drift.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import re
import shlex
import sys
import tempfile
import zipfile
from pathlib import Path

from bench_check_estimate import fly_all, table_lines
from rich.console import Console

from aqr_field.cli import main as aqr_fly
from aqr_field.flight.run_summary import summary_table

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PACKAGE = ROOT / "policies" / "demo.aqrpkg"
TIMED_ROW = "simulated / wall time"


def _rows(text: str) -> dict[str, str]:
    """``label -> value`` of every ``│ label │ value │`` line of a rich table."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        if len(cells) == 2 and cells[0]:
            rows[cells[0]] = cells[1]
    return rows


def readme_demo_block(readme: str) -> dict[str, str]:
    """The rows of the demo's summary block (the code block after "it ends with:")."""
    m = re.search(r"it ends with:\n\n```\n(.*?)```", readme, re.S)
    if not m:
        raise SystemExit("README: no demo summary block after 'it ends with:'")
    return _rows(m.group(1))


def fly_demo() -> dict:
    """The demo mission flown as the README says (``aqr-fly missions/demo.yaml``)."""
    errors = io.StringIO()
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()), \
            contextlib.redirect_stderr(errors):
        out = Path(tmp) / "run"
        rc = aqr_fly([str(ROOT / "missions" / "demo.yaml"), "--out", str(out), "--no-report",
                      "--plain"])
        if rc == 0:
            return json.loads((out / "summary.json").read_text())
    raise SystemExit(f"the demo flight exited {rc}: {errors.getvalue().strip()}")


def demo_drift(readme: str, summary: dict) -> list[str]:
    console = Console(width=200, record=True, file=io.StringIO())
    console.print(summary_table(summary))
    flown, written = _rows(console.export_text()), readme_demo_block(readme)
    drift = []
    for label, value in written.items():
        got = flown.get(label)
        if label == TIMED_ROW:  # compare the simulated seconds, not the wall clock
            value, got = value.split("/")[0].strip(), (got or "").split("/")[0].strip()
        if got != value:
            drift.append(f"README: demo '{label}': README {value!r}, the demo gives {got!r}")
    m = re.search(r"the demo's mean capture AQR \((\d+\.\d+)\)", readme)
    want = f"{summary['mean_aqr']:.2f}"
    if m and m.group(1) != want:
        drift.append(f"README: 'the demo's mean capture AQR ({m.group(1)})': the demo gives "
                     f"{want}")
    return drift


def phases_drift(readme: str) -> list[str]:
    """Table II rows against ``bench_phases.py``'s default run (3,030 episodes, seed 0)."""
    from aqr_field.training.config import TrainConfig  # torch: only with --training
    from aqr_field.training.metrics import phase_table
    from aqr_field.training.run import train

    drift = []
    for row in phase_table(train(TrainConfig(episodes=3030, seed=0)).records):
        d, a = row["detection_pct"], row["aqr"]
        ours = (f"{d[0]:.1f} +- {d[1]:.1f}", f"{a[0]:.2f} +- {a[1]:.2f}")
        m = re.search(rf"^\| {row['phase']} \| [^|]+\| ([\d.]+ \+- [\d.]+) \([^|]*\| "
                      rf"([\d.]+ \+- [\d.]+) \(", readme, re.M)
        if not m:
            drift.append(f"README: Table II has no row for phase {row['phase']}")
        elif m.groups() != ours:
            drift.append(f"README: Table II {row['phase']}: README {m.groups()}, "
                         f"bench_phases.py gives {ours}")
    return drift


def estimates_drift(readme: str) -> list[str]:
    """The check estimate-vs-flown rows (``bench_check_estimate.py``), each in the README."""
    with tempfile.TemporaryDirectory() as tmp:
        lines, _ = table_lines(fly_all(Path(tmp)))
    return [f"README: check estimate row not found (or drifted): {line}"
            for line in lines[2:] if line not in readme.splitlines()]


def package_drift() -> list[str]:
    """Run the shipped package's recorded commands; its members must come out identical."""
    with zipfile.ZipFile(PACKAGE) as zf:
        manifest = json.loads(zf.read("manifest.json"))
    shipped = {name: m["sha256"] for name, m in manifest["members"].items()}
    train_argv = shlex.split(manifest["training"]["command"])[1:]
    package_argv = shlex.split(manifest["packaging_command"])[1:]
    with tempfile.TemporaryDirectory() as tmp, _in_folder(ROOT):
        run, pkg = Path(tmp) / "run", Path(tmp) / "demo.aqrpkg"
        train_argv = _replace(train_argv, "--out", str(run)) + ["--quiet"]
        package_argv = _replace(_replace(package_argv, "--out", str(pkg)), "--from-run", str(run))
        package_argv = [a for a in package_argv if a != "--force"]
        with contextlib.redirect_stdout(io.StringIO()):
            if aqr_fly(train_argv) != 0 or aqr_fly(package_argv) != 0:
                return ["README: the shipped package's recorded commands failed"]
        with zipfile.ZipFile(pkg) as zf:
            made = {name: hashlib.sha256(zf.read(name)).hexdigest() for name in shipped}
    return [f"policies/demo.aqrpkg: {name} does not reproduce from its recorded commands "
            f"(sha256 {made[name][:12]} vs shipped {shipped[name][:12]})"
            for name in shipped if made[name] != shipped[name]]


@contextlib.contextmanager
def _in_folder(folder: Path):
    """The recorded commands name paths relative to the repository (contextlib.chdir: 3.11+)."""
    before = Path.cwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(before)


def _replace(argv: list[str], flag: str, value: str) -> list[str]:
    out = list(argv)
    out[out.index(flag) + 1] = value
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--training", action="store_true",
                    help="also retrain: Table II phases and the shipped package's hashes")
    ap.add_argument("--estimates", action="store_true",
                    help="also fly the check estimate-vs-flown table's missions")
    ap.add_argument("--readme", type=Path, default=README, help="README to check")
    args = ap.parse_args()
    readme = args.readme.read_text(encoding="utf-8")
    drift = demo_drift(readme, fly_demo())
    if args.training:
        drift += phases_drift(readme) + package_drift()
    if args.estimates:
        drift += estimates_drift(readme)
    for line in drift:
        print(line)
    checked = "demo" + (", Table II, package hashes" if args.training else "") + (
        ", check estimates" if args.estimates else "")
    print(f"{'ok' if not drift else f'{len(drift)} figure(s) drifted'}: {checked}")
    return 1 if drift else 0


if __name__ == "__main__":
    sys.exit(main())
