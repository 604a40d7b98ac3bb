"""A scout table judged on held-out fields: detection AUDC per route and where its prior points.

``evaluate_scout`` trains a table scout-only (``train_scout``; its plantations fresh, or
drawn around the true foci, or around the foci past flights point to: ``field_history``),
then flies every route
(``baselines.route_curves``) over ``held_out`` fresh fields drawn around the true foci
``field_foci``. Besides the area under the detection-vs-step curve (AUDC) per route and
its ratio to the lawnmower, it says where the table's top-K prior cells are:

- ``prior_positive_share``: the held-out fields' positives lying in the top-K cells;
- ``prior_enrichment``: that share over the cells' area share (1 = no better than chance);
- ``prior_foci_found``: true foci whose centre's cell is a top-K cell;
- ``prior_corner_cells``: top-K cells within 2 cells of the take-off cell (the artefact).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from aqr_field.errors import ConfigError
from aqr_field.mission import load_mission
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.policy.routes import ROUTE_KINDS
from aqr_field.training.baselines import curve_auc, route_curves
from aqr_field.training.config import TrainConfig, mission_overrides
from aqr_field.training.field_history import history_foci, history_grid
from aqr_field.training.run import plantation_factory, train_scout
from sim_backend.plantation import Plantation

__all__ = ["PRIORS", "evaluate_scout", "prior_metrics"]

_CORNER_CELLS = 2


def prior_metrics(
    table: ScoutQTable, plantations: Sequence[Plantation], foci: Sequence[tuple], k: int,
    start: tuple[int, int] = (0, 0),
) -> dict[str, float]:
    """Where the table's top-K cells are, against the held-out fields and the true foci."""
    cells = set(table.top_k_region(k).cells)
    shares = []
    for p in plantations:
        pos = p.positive
        col = np.minimum((p.x_m[pos] / p.width_m * table.cols).astype(int), table.cols - 1)
        row = np.minimum((p.y_m[pos] / p.length_m * table.rows).astype(int), table.rows - 1)
        inside = [(int(c), int(r)) in cells for c, r in zip(col, row, strict=True)]
        shares.append(float(np.mean(inside)) if inside else 0.0)
    share = float(np.mean(shares))
    w, length = plantations[0].width_m, plantations[0].length_m
    found = [
        (min(int(u / w * table.cols), table.cols - 1),
         min(int(v / length * table.rows), table.rows - 1)) in cells
        for u, v, _ in foci
    ]
    corner = [max(abs(c - start[0]), abs(r - start[1])) <= _CORNER_CELLS for c, r in cells]
    return {
        "prior_positive_share": share,
        "prior_enrichment": share / (len(cells) / (table.cols * table.rows)),
        "prior_foci_found": float(np.mean(found)) if found else float("nan"),
        "prior_corner_cells": float(np.sum(corner)),
    }


PRIORS = ("fresh", "oracle", "history")


def evaluate_scout(
    config: TrainConfig,
    *,
    prior: str = "fresh",
    history: Sequence[str | Path] = (),
    mission: str | Path | None = None,
    held_out: int = 20,
    field_foci: Sequence[tuple[float, float, float]] = (),
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Train a scout table and score it on held-out fields drawn around ``field_foci``.

    ``prior`` says what the training plantations know: ``fresh`` (the config as given:
    Table I everywhere unless it names foci), ``oracle`` (the true ``field_foci``) or
    ``history`` (the foci past flights' ``detections.geojson`` point to). ``mission``
    sets the field size, grids and budgets. Returns the metrics and, per route, the mean
    detection curve over the held-out fields.
    """
    if prior not in PRIORS:
        raise ConfigError(f"prior: {prior!r} is not one of {', '.join(PRIORS)}")
    truth = [tuple(f) for f in field_foci]
    if mission is not None:
        config = config.with_overrides(**mission_overrides(load_mission(mission)))
    if prior == "oracle":
        config = config.with_overrides(foci=truth)
    elif prior == "history":
        if not history:
            raise ConfigError("prior history: needs 'history' (flight run folders)")
        config = config.with_overrides(foci=history_foci(history, history_grid(history)))
    table = train_scout(config)
    fields = plantation_factory(config.with_overrides(foci=truth))
    rng = np.random.default_rng(50_000 + config.seed)  # held out: never a training draw
    plantations = [fields(rng) for _ in range(held_out)]
    curves = route_curves(table, plantations, steps=config.scout_steps,
                          start=(config.start_col, config.start_row), seed=config.seed)
    metrics: dict[str, float] = {}
    lawn = float(curve_auc(curves["lawnmower"]).mean())
    for kind in ROUTE_KINDS:
        auc = float(curve_auc(curves[kind]).mean())
        metrics[f"audc_{kind}"] = auc
        metrics[f"audc_ratio_{kind}"] = auc / lawn if lawn > 0 else float("nan")
        metrics[f"detection_{kind}"] = float(curves[kind][:, -1].mean())
    metrics.update(prior_metrics(table, plantations, truth, config.top_k,
                                 (config.start_col, config.start_row)))
    metrics["training_foci"] = float(len(config.foci))
    return metrics, {k: v.mean(axis=0) for k, v in curves.items()}
