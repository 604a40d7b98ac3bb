"""``aqr-fly train``: train the scout Q-table and the capture DQN in the headless simulator.

Writes a run folder (``aqr_field.training.run_folder``) that ``aqr-fly package`` bundles.
torch and the trainers are imported inside ``run``, so ``aqr-fly --help`` stays fast.
"""

from __future__ import annotations

import argparse
import shlex
import time
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
from rich.table import Table

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.cli.argtypes import whole_number
from aqr_field.cli.terminal import make_console
from aqr_field.errors import ConfigError
from aqr_field.mission import load_mission
from aqr_field.training.config import TrainConfig, load_config, mission_overrides
from aqr_field.training.extra import require_train_extra
from aqr_field.training.field_history import history_foci, history_grid
from aqr_field.training.metrics import final_metrics
from aqr_field.training.plots import plot_learning_curves, plot_qtable_heatmap
from aqr_field.training.run import plantation_factory, train
from aqr_field.training.run_folder import RunFolder
from sim_backend.plantation import PlantMapError, from_geojson

MAX_PLANT_MAP_BYTES = 64 << 20  # a surveyed map of a large estate is a few MB of GeoJSON


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train scout and capture policies in the headless plantation simulator",
        description="Train the scout Q-table (Watkins Q-learning) and the capture DQN "
        "(+ ICM curiosity, + AQR reward) on freshly generated plantations, and write "
        "qtable.json, capture.npz, episodes.csv, metrics.json and plots to --out.",
    )
    p.add_argument("--episodes", type=whole_number(1), default=None, metavar="N",
                   help="training episodes (default 3030, the paper's)")
    p.add_argument("--seed", type=int, default=None, help="master seed (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="run folder to create")
    p.add_argument("--config", metavar="FILE",
                   help="YAML or JSON of TrainConfig hyperparameters (unknown keys refused)")
    p.add_argument("--mission", metavar="MISSION.yaml",
                   help="train on this mission's field size, grids, altitudes and budgets")
    p.add_argument("--history", nargs="+", metavar="RUN_DIR",
                   help="field memory: draw the training plantations' disease foci from "
                   "these flights' detections.geojson (their field from their mission.yaml "
                   "unless --mission)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def command_line(args: argparse.Namespace) -> str:
    """The ``aqr-fly train ...`` line that reproduces this run, from the parsed arguments.

    Built from what was parsed, not ``sys.argv``: called through ``aqr_field.cli.main``
    (tests, notebooks) the process's argv is someone else's.
    """
    words = ["aqr-fly", "train"]
    for flag in ("episodes", "seed", "out", "config", "mission"):
        value = getattr(args, flag)
        if value is not None:
            words += [f"--{flag}", str(value)]
    if args.history:
        words += ["--history", *map(str, args.history)]
    words += [f"--{flag}" for flag in ("force", "quiet") if getattr(args, flag)]
    return shlex.join(words)


def _factory(config, mission, base_dir):
    """Plantations from the config, or from a GeoJSON plant map placed by the mission.

    A relative ``plant_map`` is read from ``base_dir`` (the config file's folder).
    """


    if config.plant_map is None:
        return plantation_factory(config)
    if mission is None:
        raise ConfigError("plant_map: needs --mission (the map's points are placed by its field)")

    grid = mission.grid_map()
    path = Path(base_dir) / config.plant_map
    args = dict(origin_lat=grid.origin_lat, origin_lon=grid.origin_lon,
                heading_deg=grid.heading_deg, width_m=grid.width_m, length_m=grid.length_m,
                contagion_p=config.contagion_p)
    try:  # sim_backend reads the map as it is: a device, FIFO or flood is refused here first
        read_bounded(path, MAX_PLANT_MAP_BYTES)
    except FileRefused as err:
        raise ConfigError(f"plant_map: {path}: {err}; refusing to read it as a plant map") from None
    except OSError:
        pass  # missing, a folder, unreadable: from_geojson says which
    try:
        from_geojson(path, rng_or_seed=0, **args)  # refuse a bad map before training starts
    except PlantMapError as err:
        raise ConfigError(str(err)) from None
    return lambda rng: from_geojson(path, rng_or_seed=rng, **args)


def run(args: argparse.Namespace) -> int:
    require_train_extra("aqr-fly train")  # before anything is read or written
    config = load_config(args.config) if args.config else TrainConfig()
    overrides: dict = {}
    mission = None
    if args.mission:

        mission = load_mission(args.mission)
        overrides.update(mission_overrides(mission))
    if args.history:
        grid = mission.grid_map() if mission else history_grid(args.history)
        if mission is None:  # train on the field the flights flew
            flown = load_mission(Path(args.history[0]) / "mission.yaml")
            overrides.update(mission_overrides(flown))
        overrides["foci"] = history_foci(args.history, grid)
    if args.episodes is not None:
        overrides["episodes"] = args.episodes
    if args.seed is not None:
        overrides["seed"] = args.seed
    if overrides:
        config = config.with_overrides(**overrides)

    factory = _factory(config, mission, Path(args.config).parent if args.config else Path.cwd())
    folder = RunFolder(args.out, force=args.force)
    folder.write_start(config, command_line(args),
                       mission=Path(args.mission).read_bytes() if mission else None)

    progress = None if args.quiet else _Progress(config.episodes)
    try:
        if progress:
            progress.start()

        def on_episode(record):
            folder.append_episode(record)
            if progress:
                progress.update(record)

        result = train(config, factory=factory, on_episode=on_episode,
                       on_checkpoint=folder.write_checkpoint)
    finally:
        if progress:
            progress.stop()
    metrics = final_metrics(result.records, result.seconds, config.seed)
    metrics["interrupted"] = result.interrupted
    metrics["capture_epsilon"] = result.capture_epsilon
    folder.write_final(result, metrics)
    if result.records:
        plot_learning_curves(result.records, folder.path / "plots" / "learning_curves.png")
        first = factory(np.random.default_rng(0))
        plot_qtable_heatmap(result.qtable, folder.path / "plots" / "qtable_heatmap.png",
                            first.width_m, first.length_m)
    _summary(metrics, folder.path)
    return 130 if result.interrupted else 0


class _Progress:
    """rich progress bar: episode, detection rate, AQR, epsilon, episodes/s."""

    def __init__(self, total: int):

        self.bar = Progress(
            TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(),
            TextColumn("det {task.fields[det]:5.1%}  AQR {task.fields[aqr]:4.2f}  "
                       "eps {task.fields[eps]:.3f}  {task.fields[rate]:6.1f} ep/s"),
            console=make_console(stderr=True),
        )
        self.task = self.bar.add_task("train", total=total, det=0.0, aqr=0.0, eps=1.0, rate=0.0)
        self._det: list[float] = []
        self._aqr: list[float] = []

    def start(self) -> None:

        self._t0 = time.perf_counter()
        self.bar.start()

    def update(self, record) -> None:

        self._det = (self._det + [record.detection_rate])[-50:]
        self._aqr = (self._aqr + [record.mean_aqr])[-50:]
        if record.episode % 10 and record.episode > 1:
            return
        rate = record.episode / max(time.perf_counter() - self._t0, 1e-9)
        self.bar.update(self.task, completed=record.episode, det=sum(self._det) / len(self._det),
                        aqr=sum(self._aqr) / len(self._aqr), eps=record.epsilon, rate=rate)

    def stop(self) -> None:
        self.bar.stop()


def _summary(metrics: dict, out) -> None:

    table = Table(title=f"{metrics['episodes']} episodes in {metrics['seconds']:.1f} s -> {out}")
    for col in ("phase", "episodes", "detection %", "yield (frames)", "mean AQR"):
        table.add_column(col)
    for name, row in metrics.get("phases", {}).items():
        det, aqr = row["detection_pct"], row["aqr"]
        table.add_row(name, row["episodes"], f"{det[0]:.1f} ± {det[1]:.1f}",
                      str(row["dataset_yield"]), f"{aqr[0]:.2f} ± {aqr[1]:.2f}")
    make_console().print(table)
