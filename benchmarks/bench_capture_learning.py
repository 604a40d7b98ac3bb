"""What makes the capture DQN learn: training variants side by side, several seeds each.

Each variant is a set of ``TrainConfig`` overrides on top of the defaults (full system:
scout + capture DQN + ICM + AQR). Per seed it trains ``--episodes`` episodes on fresh
plantations and reads the mean capture AQR (SPEC: over all capture actions, a capture
with no positive counting 0) of the Early phase (Table II's 1-200 of 3030, scaled) and
of the last 10 % of episodes, plus captures and newly framed positives per episode there.
A random capture policy (``capture_dqn: false``) is the baseline row.

    python benchmarks/bench_capture_learning.py                 # 1000 episodes x 3 seeds
    python benchmarks/bench_capture_learning.py --episodes 3030 --only default,"repeat pays"
    python benchmarks/bench_capture_learning.py --ceiling       # what the state allows, ~1 min
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from rich.console import Console
from rich.table import Table

from aqr_field.training.config import PAPER_LITERAL, TrainConfig
from aqr_field.training.metrics import phase_ranges
from aqr_field.training.run import train

VARIANTS: dict[str, dict] = {
    "random capture": {"capture_dqn": False},
    "default": {},
    "per-transition": {"dqn_update": "transition"},
    "32 updates/ep": {"dqn_updates": 32},
    "no miss penalty": {"capture_reward_miss": 0.0},
    "repeat pays": {"capture_repeat_reward": True},
    "repeat, Eq.4 only": {"capture_repeat_reward": True, "capture_reward_miss": 0.0,
                          "capture_reward_move": 0.0},
    "pitch -60": {"capture_pitch_deg": -60.0},
    "paper literal": PAPER_LITERAL,
}


def run_one(job: tuple[str, dict, int, int]) -> tuple[str, int, dict[str, float]]:
    name, overrides, seed, episodes = job
    t0 = time.perf_counter()
    res = train(TrainConfig(seed=seed, episodes=episodes, **overrides))
    recs = res.records
    a, b = phase_ranges(episodes)["Early"]
    early = [r for r in recs if a <= r.episode <= b]
    late = recs[-max(1, episodes // 10):]
    out = {
        "early": float(np.mean([r.mean_aqr for r in early])),
        "late": float(np.mean([r.mean_aqr for r in late])),
        "captures": float(np.mean([r.captures for r in late])),
        "positives": float(np.mean([r.orbits for r in late])),
        "seconds": time.perf_counter() - t0,
    }
    return name, seed, out


def ceiling(fields: int, pitches: tuple[float, ...]) -> None:
    """What the 10-d state lets a policy reach: frame AQR at every subcell of the region.

    A scout learns 600 episodes; then, on ``fields`` fresh plantations, the scout flies
    (and learns) one more episode and every one of the 25 subcells of the region handed
    over is photographed. Printed per pitch: the mean over subcells (what random captures
    get), the best subcell's mean over fields (the ceiling of a policy that knows only
    where it is), the best subcell per field (an oracle that sees the plants), the share
    of frames with a positive, the region's size and how often it changes (the scout
    keeps learning, so the subgrid moves under the capture drone), and the held-out R^2
    of a linear fit of frame AQR on the state's position and neighbour-Q features. The
    best-subcell column is picked over 25 noisy means, so it overstates the ceiling.
    """
    from aqr_field.policy.qtable import ScoutQTable
    from aqr_field.training.capture_env import CaptureEnv, CaptureSettings
    from aqr_field.training.run import make_scout, plantation_factory, scout_episode

    cfg = TrainConfig(seed=0)
    factory = plantation_factory(cfg)
    table = Table(title=f"Ceiling of a capture policy on the 10-d state ({fields} fresh "
                        "fields, 600-episode scout, nadir unless said)")
    for col in ("pitch", "random (all subcells)", "best subcell (position only)",
                "per-field best (sees plants)", "frames with a positive",
                "region cells (mean)", "distinct regions", "R^2 state -> AQR"):
        table.add_column(col, justify="right")
    for pitch in pitches:
        field_rng, scout_rng = np.random.default_rng(1), np.random.default_rng(2)
        env, scout = make_scout(cfg, factory)
        for _ in range(600):
            scout_episode(env, scout, factory(field_rng), scout_rng)
        cap = CaptureEnv(CaptureSettings(pitch_deg=pitch, orbit=False), factory)
        cap.reset(seed=0)
        aqr, feats, cells = np.zeros((fields, 25)), [], []
        for k in range(fields):
            p = factory(field_rng)
            scout_episode(env, scout, p, scout_rng)
            cap.reset(options={"plantation": p, "qtable": ScoutQTable(scout.q.copy())})
            r = cap.region
            cells.append((r.col_min, r.col_max, r.row_min, r.row_max))
            for i in range(25):
                cap.sub_col, cap.sub_row = divmod(i, 5)
                feats.append(cap._obs()[:8])
                cap._capture()
                aqr[k, i] = cap.info["capture_aqr"][-1]
        x = np.c_[np.array(feats), np.ones(len(feats))]
        y = aqr.ravel()
        train_rows = np.arange(len(y)) < 0.7 * len(y)
        w, *_ = np.linalg.lstsq(x[train_rows], y[train_rows], rcond=None)
        resid = y[~train_rows] - x[~train_rows] @ w
        r2 = 1.0 - resid.var() / y[~train_rows].var()
        table.add_row(f"{pitch:g}", f"{aqr.mean():.2f}", f"{aqr.mean(0).max():.2f}",
                      f"{aqr.max(1).mean():.2f}", f"{(aqr > 0).mean():.0%}",
                      f"{np.mean([(c1 - c0 + 1) * (r1 - r0 + 1) for c0, c1, r0, r1 in cells]):.1f}",
                      f"{len(set(cells))} / {fields}", f"{r2:.3f}")
    Console(width=140).print(table)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (cores)")
    ap.add_argument("--only", help="comma-separated variant names")
    ap.add_argument("--ceiling", action="store_true",
                    help="only the ceiling table (what the state lets any policy reach)")
    ap.add_argument("--fields", type=int, default=200, help="fresh fields for --ceiling")
    args = ap.parse_args()
    if args.ceiling:
        ceiling(args.fields, (-90.0, -60.0, -45.0))
        return
    names = args.only.split(",") if args.only else list(VARIANTS)
    jobs = [(n, VARIANTS[n], s, args.episodes) for n in names for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        done = list(pool.map(run_one, jobs))
    rows: dict[str, list[dict]] = {}
    for name, _seed, out in done:
        rows.setdefault(name, []).append(out)
    base = None
    if "random capture" in rows:
        base = np.mean([o["late"] for o in rows["random capture"]])
    table = Table(title=f"Capture learning, {args.seeds} seeds x {args.episodes} episodes "
                        f"({time.perf_counter() - t0:.0f} s)")
    for col in ("variant", "AQR early", "AQR last 10 %", "late / early", "late / random",
                "captures/ep", "new positives/ep", "s/run"):
        table.add_column(col, justify="right")
    for name in names:
        v = {k: np.array([o[k] for o in rows[name]]) for k in rows[name][0]}
        table.add_row(
            name,
            f"{v['early'].mean():.2f} ± {v['early'].std():.2f}",
            f"{v['late'].mean():.2f} ± {v['late'].std():.2f}",
            f"{(v['late'] / v['early']).mean():.2f}",
            f"{v['late'].mean() / base:.2f}" if base else "-",
            f"{v['captures'].mean():.1f}",
            f"{v['positives'].mean():.1f}",
            f"{v['seconds'].mean():.0f}",
        )
    Console(width=140).print(table)


if __name__ == "__main__":
    main()
