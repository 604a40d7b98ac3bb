"""``aqr-fly sweep SWEEP.yaml``: run a grid of trials on Ray and write its tables and plots.

Ray is the optional ``[sweep]`` extra; it is imported only when trials have to run on
it (``--local`` runs them in local processes without it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console

from aqr_field.cli.argtypes import number_between, whole_number
from aqr_field.errors import ConfigError
from aqr_field.sweep.results import write_plots, write_tables
from aqr_field.sweep.runner import (
    CODE_CHANGE_CHOICES,
    RAY_START_TIMEOUT_S,
    TrialResult,
    run_sweep,
)
from aqr_field.sweep.spec import load_sweep


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sweep",
        help="run a grid of trials (train, detector-train, eval, fly) on Ray or locally",
        description="Run every trial of SWEEP.yaml as a Ray task in its own folder under "
        "--out (finished trials are skipped, so a killed sweep resumes), then write "
        "trials.csv, summary.csv, summary.md and plots/.",
    )
    p.add_argument("sweep", metavar="SWEEP.yaml", help="the sweep file")
    p.add_argument("--out", metavar="DIR",
                   help="sweep folder (default: runs/sweeps/<sweep name>)")
    p.add_argument("--address", metavar="ADDRESS",
                   help="a running Ray cluster (ray://HOST:10001 or auto); default: local Ray")
    p.add_argument("--cpus", type=whole_number(1), default=1, metavar="N",
                   help="local Ray or --local: cores to use (default 1)")
    p.add_argument("--local", action="store_true",
                   help="run the trials in local processes, without Ray (same folders, "
                   "same resume, same result.json)")
    p.add_argument("--ray-start-timeout", type=number_between(1, 86_400), metavar="SECONDS",
                   help="how long local Ray may take to start (default: the sweep file's "
                   f"ray_start_timeout_s, else {RAY_START_TIMEOUT_S:g})")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: tables and plots of the trials already finished")
    p.add_argument("--code-changed", choices=CODE_CHANGE_CHOICES, default="refuse",
                   help="a finished trial whose result records other aqr_field sources: "
                   "refuse to go on (default), rerun it, or accept it as it is")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    spec = load_sweep(args.sweep)
    out = Path(args.out) if args.out else Path("runs") / "sweeps" / spec.name
    console = Console(stderr=True)
    total = len(spec.trials())
    seen: list[TrialResult] = []

    def on_result(r: TrialResult) -> None:
        state = "done earlier" if r.skipped else f"{r.seconds:.0f} s"
        console.print(f"[{len(seen) + 1}/{total}] {r.trial.id}: {state}")
        seen.append(r)

    def note(line: str) -> None:
        console.print(line, soft_wrap=True, markup=False, highlight=False)

    timeout = args.ray_start_timeout or spec.ray_start_timeout_s or RAY_START_TIMEOUT_S
    results = run_sweep(spec, out, Path(args.sweep).parent, address=args.address,
                        num_cpus=args.cpus, on_result=on_result, on_note=note,
                        run=not args.report_only, on_code_change=args.code_changed,
                        local=args.local, start_timeout_s=timeout)
    if not results:
        raise ConfigError(f"{out}: no finished trial to report")
    text = write_tables(spec, results, out)
    plots = write_plots(spec, results, out)
    print(text)
    for path in plots:
        print(f"plot: {path}")
    print(f"tables: {out / 'summary.md'}, {out / 'summary.csv'}, {out / 'trials.csv'}")
    return 0
