"""Summaries of a run's episode history: the paper's Table II phases and final metrics."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from aqr_field.training.run import EpisodeRecord

__all__ = ["PAPER_TABLE_II", "phase_ranges", "phase_table", "final_metrics"]

# Table II of the paper (DQN+ICM+AQR pilot): episodes, detection %, yield (frames), AQR
PAPER_TABLE_II = {
    "Early": ((1, 200), (34.2, 12.4), 3847, (1.21, 0.31)),
    "Mid": ((500, 1000), (71.6, 8.7), 18204, (1.89, 0.22)),
    "Converged": ((3000, 3030), (98.1, 1.2), 42553, (2.54, 0.11)),
}
PAPER_EPISODES = 3030


def phase_ranges(episodes: int) -> dict[str, tuple[int, int]]:
    """Inclusive episode ranges of Early / Mid / Converged, Table II's scaled to the run.

    A 3030-episode run gets the paper's 1-200, 500-1000, 3000-3030; a shorter run the
    same fractions of its length (each phase at least one episode).
    """
    out = {}
    for name, ((lo, hi), *_rest) in PAPER_TABLE_II.items():
        a = max(1, round(lo * episodes / PAPER_EPISODES))
        b = max(a, round(hi * episodes / PAPER_EPISODES))
        out[name] = (a, min(b, episodes))
    return out


def phase_table(records: Sequence[EpisodeRecord]) -> list[dict]:
    """Per phase: episodes, detection % (mean, sd), yield (frames in the phase and since
    episode 1: Table II's yields read as cumulative counts), mean AQR (mean, sd)."""
    rows = []
    for name, (a, b) in phase_ranges(len(records)).items():
        sel = [r for r in records if a <= r.episode <= b]
        det = np.array([r.detection_rate for r in sel]) * 100
        aqr = np.array([r.mean_aqr for r in sel])
        rows.append(
            {
                "phase": name,
                "episodes": f"{a}-{b}",
                "detection_pct": (float(det.mean()), float(det.std())),
                "dataset_yield": int(sum(r.dataset_yield for r in sel)),
                "cumulative_yield": int(sum(r.dataset_yield for r in records if r.episode <= b)),
                "aqr": (float(aqr.mean()), float(aqr.std())),
                "intrinsic": float(np.mean([r.mean_intrinsic for r in sel])),
            }
        )
    return rows


def final_metrics(records: Sequence[EpisodeRecord], seconds: float, seed: int) -> dict:
    """``metrics.json``: converged detection and AQR, early AQR, yield, time, seed."""
    phases = {row["phase"]: row for row in phase_table(records)} if records else {}
    out = {
        "episodes": len(records),
        "seconds": round(float(seconds), 2),
        "episodes_per_second": round(len(records) / seconds, 2) if seconds > 0 else None,
        "seed": seed,
        "dataset_yield_total": int(sum(r.dataset_yield for r in records)),
        "orbits_total": int(sum(r.orbits for r in records)),
    }
    if phases:
        out.update(
            {
                "detection_rate": phases["Converged"]["detection_pct"][0] / 100,
                "detection_rate_early": phases["Early"]["detection_pct"][0] / 100,
                "mean_aqr_early": phases["Early"]["aqr"][0],
                "mean_aqr_mid": phases["Mid"]["aqr"][0],
                "mean_aqr_converged": phases["Converged"]["aqr"][0],
                "phases": phases,
            }
        )
    return out
