"""One trial of a sweep, by kind: what it runs in its folder and the metrics it returns.

- ``train``: ``aqr-fly train``'s own command (parameters: ``TrainConfig`` keys, plus
  ``mission`` and ``history``), run folder ``run/``; metrics: ``metrics.json``'s scalars
  and, per Table II window (``early``, ``converged``), the means of the episode columns.
- ``eval``: a scout table trained scout-only (``TrainConfig`` keys; ``prior`` fresh,
  oracle or history with ``history`` run folders; ``mission``), flown by every route over
  ``held_out`` fresh fields drawn around the true ``field_foci``; metrics: detection AUDC
  per route and where the top-K prior points (``aqr_field.training.route_eval``);
  ``detection_curves.csv``.
- ``fly``: ``aqr-fly rehearse MISSION`` (parameters: ``mission``, ``seed``, ``wind``,
  ``gps_sigma``, ``route``, ``fault``, ``image_size``, ``no_images``), run folder ``run/``;
  metrics: ``summary.json``'s numbers, flattened (``vehicles.scout.distance_m``).
- ``detector-train``: ``aqr-fly detector train DATASET`` (parameters: ``dataset``,
  ``epochs``, ``imgsz``, ``seed``, ``batch``), model and run folder in the trial folder;
  metrics: mAP@0.5 (``ap50``), mAP@0.5:0.95 (``ap50_95``), precision, recall and
  per-class AP on the dataset's val split.

Paths in parameters are relative to the sweep file's folder. Every kind runs in the
calling process: the runner makes each one a Ray task.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from aqr_field.errors import ConfigError
from aqr_field.training.config import TrainConfig
from aqr_field.training.metrics import phase_ranges

__all__ = ["TRIAL_RUNNERS", "run_trial", "check_params", "EPISODE_METRICS"]

EPISODE_METRICS = ("detection_rate", "mean_aqr", "dataset_yield", "orbits",
                   "positives_framed")
# run facts, not outcomes (wall time lives in the trial's own "seconds")
_NOT_METRICS = {"seconds", "episodes_per_second", "seed", "episodes", "interrupted",
                "wall_time_s", "sim_wall_ratio"}
_PATH_KEYS = ("mission", "history", "plant_map", "dataset")
_TRAIN_EXTRA = ("mission", "history")
_EVAL_EXTRA = ("prior", "history", "mission", "held_out", "field_foci")
_DETECTOR_KEYS = ("dataset", "epochs", "imgsz", "seed", "batch")
_FLY_KEYS = ("mission", "seed", "wind", "gps_sigma", "route", "fault", "image_size",
             "no_images", "backend")


def _resolved(params: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    out = dict(params)
    for key in _PATH_KEYS:
        if key in out and out[key] is not None:
            value = out[key]
            if isinstance(value, list):
                out[key] = [str((base_dir / v).resolve()) for v in value]
            else:
                out[key] = str((base_dir / value).resolve())
    return out


def _config(params: dict[str, Any], extra: tuple[str, ...]) -> TrainConfig:
    keys = {k: v for k, v in params.items() if k not in extra}
    return TrainConfig().with_overrides(**keys)


def check_params(kind: str, params: dict[str, Any]) -> None:
    """Refuse a trial's parameters before anything runs (``ConfigError``, one line)."""
    if kind == "train":
        _config(params, _TRAIN_EXTRA)
    elif kind == "eval":
        _config(params, _EVAL_EXTRA)
    elif kind == "fly":
        unknown = sorted(set(params) - set(_FLY_KEYS))
        if unknown:
            raise ConfigError(f"unknown fly parameter {unknown[0]!r} "
                              f"(fly takes {', '.join(_FLY_KEYS)})")
        if "mission" not in params:
            raise ConfigError("fly: parameter 'mission' is required")
    elif kind == "detector-train":
        _detector_commands()
        unknown = sorted(set(params) - set(_DETECTOR_KEYS))
        if unknown:
            raise ConfigError(f"unknown detector-train parameter {unknown[0]!r} "
                              f"(detector-train takes {', '.join(_DETECTOR_KEYS)})")
        if "dataset" not in params:
            raise ConfigError("detector-train: parameter 'dataset' is required")


def _cli(argv: list[str]) -> int:
    """Run one ``aqr-fly`` subcommand in this process; ``AqrError`` propagates."""
    # the CLI dispatcher imports every subcommand; a trial runs only in a worker
    from aqr_field.cli import build_parser

    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


def _window_means(rows: list[dict[str, str]], window: tuple[int, int]) -> dict[str, float]:
    a, b = window
    sel = [r for r in rows if a <= int(r["episode"]) <= b]
    out = {}
    for key in EPISODE_METRICS:
        vals = [float(r[key]) for r in sel if key in r]
        if vals:
            out[key] = float(np.mean(vals))
    return out


def _scalars(doc: Any, prefix: str = "") -> dict[str, float]:
    """Numbers of a JSON document, flattened with dots; bools as 0/1, others dropped."""
    out: dict[str, float] = {}
    if isinstance(doc, dict):
        for k, v in doc.items():
            out.update(_scalars(v, f"{prefix}{k}."))
    elif isinstance(doc, bool):
        out[prefix[:-1]] = float(doc)
    elif isinstance(doc, int | float) and math.isfinite(doc):
        out[prefix[:-1]] = float(doc)
    return out


def run_train(params: dict[str, Any], folder: Path) -> dict[str, float]:
    config = _config(params, _TRAIN_EXTRA)
    cfg_path = folder / "config.yaml"
    cfg_path.write_text(yaml.safe_dump(config.model_dump(mode="json")), encoding="utf-8")
    run = folder / "run"
    argv = ["train", "--config", str(cfg_path), "--out", str(run), "--quiet", "--force"]
    if params.get("mission"):
        argv += ["--mission", params["mission"]]
    if params.get("history"):
        argv += ["--history", *params["history"]]
    _cli(argv)
    metrics = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
    out = {k: v for k, v in _scalars(metrics).items()
           if not k.startswith("phases.") and k not in _NOT_METRICS}
    with open(run / "episodes.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if rows:
        episodes = len(rows)
        early = phase_ranges(episodes)["Early"]
        a, b = phase_ranges(episodes)["Converged"]
        span = max(b - a + 1, min(30, episodes))  # at least 30 episodes when the run allows
        windows = {"early": early, "converged": (episodes - span + 1, episodes)}
        for name, window in windows.items():
            for key, value in _window_means(rows, window).items():
                out[f"{name}_{key}"] = value
    (folder / "episodes.csv").write_bytes((run / "episodes.csv").read_bytes())
    return out


def run_eval(params: dict[str, Any], folder: Path) -> dict[str, float]:
    # route evaluation pulls in the scout trainer; only eval trials need it
    from aqr_field.training.route_eval import evaluate_scout

    config = _config(params, _EVAL_EXTRA)
    metrics, curves = evaluate_scout(
        config, prior=params.get("prior", "fresh"), history=params.get("history") or [],
        mission=params.get("mission"), held_out=int(params.get("held_out", 20)),
        field_foci=[tuple(f) for f in params.get("field_foci") or []],
    )
    names = list(curves)
    lines = ["step," + ",".join(names)]
    for t in range(len(curves[names[0]])):
        lines.append(f"{t}," + ",".join(f"{curves[n][t]:.6g}" for n in names))
    (folder / "detection_curves.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return metrics


def run_fly(params: dict[str, Any], folder: Path) -> dict[str, float]:
    run = folder / "run"
    argv = ["rehearse", params["mission"], "--out", str(run), "--force", "--no-report",
            "--plain"]
    for key in ("seed", "wind", "gps_sigma", "route", "image_size", "backend"):
        if params.get(key) is not None:
            argv += [f"--{key.replace('_', '-')}", str(params[key])]
    faults = params.get("fault") or []
    for fault in [faults] if isinstance(faults, str) else faults:
        argv += ["--fault", str(fault)]
    if params.get("no_images"):
        argv.append("--no-images")
    _cli(argv)
    summary = _scalars(json.loads((run / "summary.json").read_text(encoding="utf-8")))
    return {k: v for k, v in summary.items() if k not in _NOT_METRICS}


def _detector_commands() -> None:
    from aqr_field.cli import COMMAND_MODULES

    if "detector" not in COMMAND_MODULES:
        raise ConfigError("detector-train: this installation has no 'aqr-fly detector' command")


def run_detector_train(params: dict[str, Any], folder: Path) -> dict[str, float]:
    """``aqr-fly detector train DATASET`` (its best-val epoch exported), scored on the
    dataset's val split by ``detector eval``'s own scorer."""
    model, run = folder / "model.onnx", folder / "run"
    argv = ["detector", "train", params["dataset"], "--out", str(model), "--run-dir", str(run),
            "--quiet", "--force"]
    for key in ("epochs", "imgsz", "seed", "batch"):
        if params.get(key) is not None:
            argv += [f"--{key}", str(params[key])]
    _cli(argv)
    metrics = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
    config = json.loads((run / "config.json").read_text(encoding="utf-8"))
    scores = next(iter(metrics.get("val", {}).values()), None)
    if scores is None:
        raise ConfigError(f"detector-train: {params['dataset']} has no val split to score")
    out = {"train_frames": float(config["train_frames"]),
           "val_frames": float(config["val_frames"]),
           "best_epoch": float(metrics["best_epoch"])}
    overall = scores["overall"]
    for key in ("ap50", "ap50_95", "precision", "recall"):
        if overall.get(key) is not None:
            out[key] = float(overall[key])
    for name, row in scores.get("classes", {}).items():
        if row.get("ap50") is not None:
            out[f"ap50_{name}"] = float(row["ap50"])
    return out


TRIAL_RUNNERS: dict[str, Callable[[dict[str, Any], Path], dict[str, float]]] = {
    "train": run_train,
    "eval": run_eval,
    "fly": run_fly,
    "detector-train": run_detector_train,
}


def run_trial(kind: str, params: dict[str, Any], folder: str | Path,
              base_dir: str | Path) -> dict[str, float]:
    """Run one trial in ``folder`` (created); returns its metrics (name -> number)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return TRIAL_RUNNERS[kind](_resolved(params, Path(base_dir)), folder)
