"""`aqr-fly report RUN_DIR`: one self-contained HTML page about a mission or training run."""

from __future__ import annotations

import argparse

from aqr_field.report import write_report


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "report",
        help="write one self-contained HTML report of a mission or training run",
        description=(
            "Field map with both drones' paths, detections and orbits, detection curve, "
            "KF error, AQR histogram, sample frames, Q-table heatmap and training curves, "
            "from whatever the run folder holds. Images are embedded; no network needed."
        ),
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="run folder (mission or training)")
    parser.add_argument("--out", metavar="FILE", help="HTML file (default RUN_DIR/report.html)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    print(f"wrote {write_report(args.run_dir, args.out)}")
    return 0
