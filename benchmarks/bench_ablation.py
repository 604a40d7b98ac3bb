"""The ablation the paper deferred: scout only / +DQN / +ICM / +AQR, over several seeds.

Arms (``aqr_field.training.config.ABLATIONS``):

- scout only: the scout Q-table; the capture drone flies the region at random;
- +DQN: the capture DQN, rewarded a plain +1 per newly framed positive (no AQR);
- +ICM: + the curiosity bonus;
- +AQR: + the Eq. 4 reward (the full system);

and, for reference, a scripted capture spiral that photographs every subcell once
(no learning: the best a policy blind to the plants can plan).

Every arm trains from the same seeds on fresh plantations; per seed the converged phase
(the last 1 % of episodes, as Table II's 3000-3030) is averaged. Prints mean +- sd over
seeds of detection rate, mean capture AQR, dataset yield per episode and positives
captured (orbits) per episode, and the ratio of each arm's AQR to scout only.

    python benchmarks/bench_ablation.py                  # 5 seeds x 300 episodes, ~4 min
    python benchmarks/bench_ablation.py --episodes 3030 --plot runs/ablation.png
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from aqr_field.training.config import ABLATIONS, SPIRAL_BASELINE, TrainConfig
from aqr_field.training.metrics import phase_ranges
from aqr_field.training.run import train

METRICS = ("detection_rate", "mean_aqr", "dataset_yield", "orbits")


def converged(records, episodes: int) -> dict[str, float]:
    a, b = phase_ranges(episodes)["Converged"]
    window = max(b - a + 1, min(30, episodes))  # at least 30 episodes when the run allows
    sel = records[-window:]
    return {k: float(np.mean([getattr(r, k) for r in sel])) for k in METRICS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--plot", metavar="PNG", help="also plot the AQR curves per arm")
    args = ap.parse_args()

    t0 = time.perf_counter()
    results: dict[str, list[dict[str, float]]] = {}
    curves: dict[str, list[np.ndarray]] = {}
    arms = {**ABLATIONS, "spiral (scripted)": SPIRAL_BASELINE}
    for arm, switches in arms.items():
        for seed in range(args.seeds):
            config = TrainConfig(seed=seed, episodes=args.episodes, **switches)
            res = train(config)
            results.setdefault(arm, []).append(converged(res.records, args.episodes))
            curves.setdefault(arm, []).append(np.array([r.mean_aqr for r in res.records]))
    base = np.array([r["mean_aqr"] for r in results["scout-only"]])
    table = Table(title=f"Ablation, {args.seeds} seeds x {args.episodes} episodes, converged "
                        f"phase, mean ± sd over seeds ({time.perf_counter() - t0:.0f} s)")
    for col in ("arm", "detection %", "mean capture AQR", "AQR / scout only",
                "yield (frames/ep)", "positives captured / ep"):
        table.add_column(col, justify="right")
    for arm, rows in results.items():
        v = {k: np.array([r[k] for r in rows]) for k in METRICS}
        table.add_row(
            arm,
            f"{100 * v['detection_rate'].mean():.1f} ± {100 * v['detection_rate'].std():.1f}",
            f"{v['mean_aqr'].mean():.2f} ± {v['mean_aqr'].std():.2f}",
            f"{(v['mean_aqr'] / base).mean():.2f}",
            f"{v['dataset_yield'].mean():.1f} ± {v['dataset_yield'].std():.1f}",
            f"{v['orbits'].mean():.2f} ± {v['orbits'].std():.2f}",
        )
    Console(width=140).print(table)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from aqr_field.training.plots import rolling_mean

        fig, ax = plt.subplots(figsize=(8, 4))
        for arm, cs in curves.items():
            m = rolling_mean(np.mean(cs, axis=0), 50)
            ax.plot(np.arange(1, m.size + 1), m, label=arm)
        ax.set_xlabel("episode")
        ax.set_ylabel("mean capture AQR (50-episode mean, over seeds)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
