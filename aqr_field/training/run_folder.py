"""The run folder ``aqr-fly train --out`` writes, the contract ``aqr-fly package`` reads.

::

    qtable.json      ScoutQTable.save (the scout policy)
    capture.npz      float32 fc1.weight .. fc3.bias, torch (out, in) layout, np.savez
                     (absent when the capture DQN was switched off)
    config.json      the full TrainConfig
    metrics.json     final metrics (detection, AQR early/converged, episodes, seconds, seed)
    command.txt      the exact command line
    episodes.csv     one row per episode (``run.CSV_FIELDS``)
    plots/*.png      learning_curves.png, qtable_heatmap.png
    checkpoints/     ep00500/{qtable.json, capture.npz}, ...

Every file is written to a temporary name and moved into place, so a killed run never
leaves a half-written policy behind.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.errors import ConfigError
from aqr_field.policy.package import RUN_MISSION
from aqr_field.training.config import TrainConfig
from aqr_field.training.run import CSV_FIELDS, EpisodeRecord, TrainResult, record_dict

__all__ = ["RunFolder"]


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v, np.float32) for k, v in arrays.items()})
    return buf.getvalue()


class RunFolder:
    """Creates ``--out`` (refusing a non-empty one unless ``force``) and writes into it."""

    def __init__(self, path: str | Path, force: bool = False):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"--out {self.path}: exists and is not a folder")
        if self.path.is_dir() and any(self.path.iterdir()) and not force:
            raise ConfigError(
                f"--out {self.path}: folder exists and is not empty (use --force to overwrite)"
            )
        try:
            (self.path / "plots").mkdir(parents=True, exist_ok=True)
            (self.path / "checkpoints").mkdir(exist_ok=True)
        except OSError as err:
            raise ConfigError(f"--out {self.path}: cannot create ({err.strerror})") from None
        self._csv_file = open(self.path / "episodes.csv", "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.DictWriter(self._csv_file, fieldnames=CSV_FIELDS)
        self._csv.writeheader()

    def write_start(self, config: TrainConfig, command: str, mission: bytes | None = None) -> None:
        """The command, the config and (``--mission``) the mission file trained for, which
        ``aqr-fly package --from-run`` records as the package's field."""
        write_atomic(self.path / "command.txt", (command + "\n").encode())
        text = json.dumps(config.model_dump(mode="json"), indent=2) + "\n"
        write_atomic(self.path / "config.json", text.encode())
        if mission is not None:
            write_atomic(self.path / RUN_MISSION, mission)

    def append_episode(self, record: EpisodeRecord) -> None:
        row = record_dict(record)
        for key in ("detection_rate", "mean_aqr", "mean_intrinsic", "epsilon",
                    "capture_epsilon", "scout_reward"):
            row[key] = f"{row[key]:.6g}"
        self._csv.writerow(row)
        if record.episode % 100 == 0:
            self._csv_file.flush()

    def write_policies(self, folder: Path, result: TrainResult) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        result.qtable.save(folder / "qtable.json")
        if result.capture_arrays is not None:
            write_atomic(folder / "capture.npz", _npz_bytes(result.capture_arrays))

    def write_checkpoint(self, episode: int, result: TrainResult) -> None:
        self.write_policies(self.path / "checkpoints" / f"ep{episode:05d}", result)
        self._csv_file.flush()

    def write_final(self, result: TrainResult, metrics: dict) -> None:
        self._csv_file.close()
        self.write_policies(self.path, result)
        text = json.dumps(metrics, indent=2) + "\n"
        write_atomic(self.path / "metrics.json", text.encode())
