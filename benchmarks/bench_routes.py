"""Scout routes side by side: detection within the budget and how early it comes.

Trains a scout Q-table with the paper's learner on fields whose disease recurs around a
focus (north-east of the field), then flies every route kind over the same fresh
fields from the same start and prints, per route: positives detected within the
200-step budget, the area under the detection-versus-step curve (mean detection rate
over the steps; 1.0 would be everything at step 0), the step at which 90 % is reached,
and the cells covered; with ratios against the lawnmower.

    python benchmarks/bench_routes.py [--episodes 2000] [--fields 30] [--seed 0]
"""

from __future__ import annotations

import argparse

import numpy as np

from aqr_field.policy.qtable import ACTIONS, ScoutQTable
from aqr_field.policy.routes import ROUTE_KINDS, plan_route
from aqr_field.training.scout_env import ScoutEnv
from aqr_field.training.scout_q import ScoutQLearner
from sim_backend.plantation import generate_plantation

FOCI = [(80.0, 55.0, 12.0)]  # field frame (u, v, radius) metres, in a 105 m x 75 m field
STEPS = 200


def field_factory(rng: np.random.Generator):
    return generate_plantation(rng, foci=FOCI)


def train(episodes: int, seed: int) -> ScoutQTable:
    rng = np.random.default_rng(seed)
    env = ScoutEnv(field_factory, max_steps=STEPS)
    learner = ScoutQLearner()
    for ep in range(episodes):
        s, _ = env.reset(seed=seed * 100_000 + ep)
        total, done = 0.0, False
        while not done:
            a = learner.act(int(s), rng)
            s2, r, _, done, _ = env.step(a)
            learner.observe(int(s), a, r, int(s2))
            s, total = s2, total + r
        learner.end_episode(total, rng)
    return ScoutQTable(learner.q, metadata={"episodes": episodes, "seed": seed})


def fly(kind: str, table: ScoutQTable, field_seed: int) -> tuple[np.ndarray, int]:
    """Detection rate after each step (0..STEPS) and the number of cells visited."""
    env = ScoutEnv(field_factory, max_steps=STEPS)
    _, info = env.reset(seed=field_seed)
    route = plan_route(kind, table, 10, 10, start=(0, 0), steps=STEPS, rng=field_seed)
    curve = [info["detection_rate"]]
    for step in route:
        _, _, _, _, info = env.step(ACTIONS.index(step.action))
        curve.append(info["detection_rate"])
    curve += [curve[-1]] * (STEPS + 1 - len(curve))  # a route that ends early holds its score
    return np.array(curve), len({(0, 0)} | {(s.col, s.row) for s in route})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2000, help="scout training episodes")
    ap.add_argument("--fields", type=int, default=30, help="fresh evaluation fields")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    table = train(args.episodes, args.seed)
    results = {}
    for kind in ROUTE_KINDS:
        curves, cells = zip(
            *(fly(kind, table, 10_000_000 + args.seed * 1000 + i) for i in range(args.fields)),
            strict=True,
        )
        c = np.array(curves)
        reach90 = [int(np.argmax(x >= 0.9)) if x[-1] >= 0.9 else np.nan for x in c]
        results[kind] = {
            "final": c[:, -1].mean(),
            "auc": c[:, 1:].mean(),
            "reach90": np.nanmean(reach90) if not np.all(np.isnan(reach90)) else np.nan,
            "reached": np.mean(~np.isnan(reach90)),
            "cells": np.mean(cells),
        }

    base = results["lawnmower"]
    print(f"scout routes, {args.episodes} training episodes, {args.fields} fresh fields with "
          f"a disease focus, {STEPS} steps, start (0, 0)")
    print(f"{'route':<15}{'detected':>9}{'AUC':>8}{'step@90%':>10}{'fields@90%':>11}"
          f"{'cells':>7}{'AUC/lawnmower':>15}")
    for kind, r in results.items():
        print(f"{kind:<15}{r['final']:>9.3f}{r['auc']:>8.3f}{r['reach90']:>10.1f}"
              f"{r['reached']:>11.0%}{r['cells']:>7.1f}{r['auc'] / base['auc']:>15.2f}")


if __name__ == "__main__":
    main()
