"""Scout routes side by side: detection within 200 steps and how early it comes.

For each seed, a scout table is trained (scout only, paper hyperparameters), then
``greedy`` (the paper's literal rollout), ``value-coverage`` (our default), ``lawnmower``
and ``random`` fly the same held-out plantations in one run. Two cases:

- fresh: trained and evaluated on freshly randomised fields (Table I everywhere);
- foci: a field whose disease foci recur (3 foci drawn per seed); the table is trained
  on that field, the held-out plantations are new draws around the same foci.

Prints mean +- sd over seeds of detection at 50 and 200 steps and of the normalised area
under the detection-vs-step curve (AUC, 1.0 = everything found at step 1), the AUC
ratio to the lawnmower, beside the paper's 98.1 %.

    python benchmarks/bench_scout_routes.py            # 5 seeds, 1500 episodes: ~2 min
    python benchmarks/bench_scout_routes.py --episodes 3030 --plot runs/routes.png
"""

from __future__ import annotations

import argparse
import functools
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from aqr_field.policy.routes import ROUTE_KINDS
from aqr_field.training.baselines import curve_auc, route_curves
from aqr_field.training.config import TrainConfig
from aqr_field.training.run import train_scout
from sim_backend.plantation import generate_plantation

PAPER_DETECTION = 98.1


def field_foci(seed: int, n: int = 3) -> list[tuple[float, float, float]]:
    """Recurring foci of one field (u, v, radius), metres, inside the 105 x 75 m field."""
    rng = np.random.default_rng(1000 + seed)
    return [(float(rng.uniform(10, 95)), float(rng.uniform(10, 65)), float(rng.uniform(6, 10)))
            for _ in range(n)]


def run_case(case: str, seeds: int, episodes: int, held_out: int) -> dict[str, np.ndarray]:
    """Per route: (seeds, steps + 1) curves, each the mean over that seed's held-out fields."""
    per_seed: dict[str, list[np.ndarray]] = {k: [] for k in ROUTE_KINDS}
    for seed in range(seeds):
        foci = field_foci(seed) if case == "foci" else []
        config = TrainConfig(seed=seed, episodes=episodes, foci=foci)
        factory = functools.partial(generate_plantation, foci=foci)
        table = train_scout(config, factory)
        rng = np.random.default_rng(50_000 + seed)  # held out: never seen in training
        plantations = [factory(rng) for _ in range(held_out)]
        for kind, curves in route_curves(table, plantations, seed=seed).items():
            per_seed[kind].append(curves.mean(axis=0))
    return {k: np.array(v) for k, v in per_seed.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=1500, help="scout training episodes")
    ap.add_argument("--held-out", type=int, default=20, help="evaluation fields per seed")
    ap.add_argument("--plot", metavar="PNG", help="also plot the mean curves")
    args = ap.parse_args()

    t0 = time.perf_counter()
    results = {case: run_case(case, args.seeds, args.episodes, args.held_out)
               for case in ("fresh", "foci")}
    table = Table(title=f"Scout routes, 200-step budget, {args.seeds} seeds x "
                        f"{args.held_out} held-out fields, tables trained {args.episodes} "
                        f"episodes ({time.perf_counter() - t0:.0f} s)")
    for col in ("fields", "route", "detection @50 %", "detection @200 %", "AUC",
                "AUC / lawnmower", "steps to 90 %", "paper @200"):
        table.add_column(col, justify="right")
    for case, res in results.items():
        lawn_auc = curve_auc(res["lawnmower"])
        for kind in ROUTE_KINDS:
            curves = res[kind]
            det = curves[:, -1] * 100
            auc = curve_auc(curves)
            reach = [int(np.argmax(c >= 0.9)) if c[-1] >= 0.9 else None for c in curves]
            reach_txt = (f"{np.mean([r for r in reach if r is not None]):.0f}"
                         if all(r is not None for r in reach) else "never (some seeds)")
            early = curves[:, 50] * 100
            table.add_row(case, kind, f"{early.mean():.1f} ± {early.std():.1f}",
                          f"{det.mean():.1f} ± {det.std():.1f}",
                          f"{auc.mean():.3f} ± {auc.std():.3f}",
                          f"{(auc / lawn_auc).mean():.2f}", reach_txt,
                          f"{PAPER_DETECTION}" if kind == "greedy" else "")
    Console(width=140).print(table)
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
        for ax, (case, res) in zip(axes, results.items(), strict=True):
            for kind in ROUTE_KINDS:
                m = res[kind].mean(axis=0) * 100
                ax.plot(np.arange(m.size), m, label=kind)
            ax.axhline(PAPER_DETECTION, color="k", ls=":", lw=0.8, label="paper 98.1 %")
            ax.set_title(f"{case} fields")
            ax.set_xlabel("scout step")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("positives detected (%)")
        axes[1].legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
