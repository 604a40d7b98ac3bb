"""Our Early / Mid / Converged phases beside the paper's Table II (DQN+ICM+AQR).

Trains the full system (or reads a finished run folder) and prints, per phase, detection
rate, dataset yield (frames in the phase) and mean capture AQR beside the paper's.
Phases are Table II's episode ranges (1-200, 500-1000, 3000-3030) for a 3030-episode run.

    python benchmarks/bench_phases.py                     # trains 3030 episodes, ~2 min
    python benchmarks/bench_phases.py --foci              # a field whose foci recur
    python benchmarks/bench_phases.py --run runs/NAME     # read runs/NAME/episodes.csv
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from rich.console import Console
from rich.table import Table

from aqr_field.training.config import TrainConfig
from aqr_field.training.metrics import PAPER_TABLE_II, phase_table
from aqr_field.training.run import EpisodeRecord, train

# one fixed field with three recurring disease foci (u, v, radius), metres
FOCI = [(62.4, 27.1, 8.0), (23.0, 52.6, 9.0), (86.0, 60.0, 7.0)]


def read_run(folder: Path) -> list[EpisodeRecord]:
    types = EpisodeRecord.__annotations__
    with (folder / "episodes.csv").open() as f:
        return [EpisodeRecord(**{k: (float if types[k] == "float" else int)(v)
                                 for k, v in row.items()}) for row in csv.DictReader(f)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, help="a finished aqr-fly train run folder")
    ap.add_argument("--episodes", type=int, default=3030)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--foci", action="store_true", help="train on a field whose foci recur")
    args = ap.parse_args()
    if args.run:
        records, label = read_run(args.run), str(args.run)
    else:
        config = TrainConfig(episodes=args.episodes, seed=args.seed,
                             foci=FOCI if args.foci else [])
        result = train(config)
        records = result.records
        label = (f"{args.episodes} episodes, seed {args.seed}, "
                 f"{'recurring foci' if args.foci else 'fresh fields'}, {result.seconds:.0f} s")
    table = Table(title=f"Training phases: ours ({label}) vs paper Table II")
    for col in ("phase", "episodes", "detection % ours", "paper", "yield ours (phase)",
                "ours (cumulative)", "paper", "AQR ours", "paper"):
        table.add_column(col, justify="right")
    for row in phase_table(records):
        (_, (pd, psd), pyield, (pa, pasd)) = PAPER_TABLE_II[row["phase"]]
        d, a = row["detection_pct"], row["aqr"]
        table.add_row(row["phase"], row["episodes"], f"{d[0]:.1f} ± {d[1]:.1f}",
                      f"{pd} ± {psd}", f"{row['dataset_yield']:,}",
                      f"{row['cumulative_yield']:,}", f"{pyield:,}",
                      f"{a[0]:.2f} ± {a[1]:.2f}", f"{pa} ± {pasd}")
    Console(width=140).print(table)


if __name__ == "__main__":
    main()
