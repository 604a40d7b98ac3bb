"""Scout environment speed beside gymnasium's CartPole-v1, measured in the same run.

Random actions, resets included (a scout reset draws a fresh 1,500-plant plantation and
precomputes its sensor coverage); one extra row times the vectorised steps alone.
Prints steps per second of CartPole-v1, ScoutEnv and VecScoutEnv (``--envs``
plantations at once), and the ratios to CartPole; then the plantation's radius query
(k-d tree) beside a brute-force numpy distance test.

    python benchmarks/bench_train.py                 # ~20 s
    python benchmarks/bench_train.py --steps 400000 --envs 256
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from rich.console import Console
from rich.table import Table

from aqr_field.training.scout_env import ScoutEnv, VecScoutEnv
from sim_backend.plantation import generate_plantation


def cartpole(steps: int) -> float:
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(2)))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def scout(steps: int) -> float:
    env = ScoutEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for _ in range(steps):
        _, _, _, trunc, _ = env.step(int(rng.integers(5)))
        if trunc:
            env.reset()
    return steps / (time.perf_counter() - t)


def scout_vec(steps: int, n_envs: int, resets: bool = True) -> float:
    """Steps/s of the vectorised env; ``resets=False`` times the steps alone."""
    env = VecScoutEnv(n_envs)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    elapsed, done = 0.0, 0
    while done < steps:
        actions = rng.integers(5, size=n_envs)
        t = time.perf_counter()
        _, _, _, trunc, _ = env.step(actions)
        if trunc[0] and resets:
            env.reset()
        elapsed += time.perf_counter() - t
        if trunc[0] and not resets:
            env.reset()
        done += n_envs
    return done / elapsed


def radius_queries(n: int = 20_000) -> tuple[float, float]:
    """Microseconds per 8 m radius query over 1,500 plants: k-d tree vs brute force."""
    p = generate_plantation(0)
    xy = np.random.default_rng(0).uniform([0, 0], [p.width_m, p.length_m], size=(n, 2))
    t = time.perf_counter()
    for x, y in xy:
        p.query_radius(x, y, 8.0)
    tree = (time.perf_counter() - t) / n * 1e6
    t = time.perf_counter()
    for x, y in xy:
        np.flatnonzero(np.hypot(p.x_m - x, p.y_m - y) <= 8.0)
    brute = (time.perf_counter() - t) / n * 1e6
    return tree, brute


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--envs", type=int, default=64)
    args = ap.parse_args()
    rates = {
        "gymnasium CartPole-v1": cartpole(args.steps),
        "ScoutEnv (single)": scout(args.steps),
        f"VecScoutEnv ({args.envs} plantations)": scout_vec(args.steps * 4, args.envs),
        f"VecScoutEnv ({args.envs}), steps only": scout_vec(args.steps * 4, args.envs, False),
    }
    base = rates["gymnasium CartPole-v1"]
    table = Table(title="environment steps per second, resets included, one process")
    table.add_column("environment")
    table.add_column("steps/s", justify="right")
    table.add_column("x CartPole-v1", justify="right")
    for name, rate in rates.items():
        table.add_row(name, f"{rate:,.0f}", f"{rate / base:.2f}")
    Console(width=140).print(table)
    tree, brute = radius_queries()
    print(f"query_radius over 1,500 plants: k-d tree {tree:.1f} us, brute-force numpy "
          f"{brute:.1f} us per query ({brute / tree:.1f}x)")


if __name__ == "__main__":
    main()
