"""The sweep file (``aqr-fly sweep SWEEP.yaml``): a grid of trials, validated with pydantic.

::

    name: ablation
    kind: train                 # train | detector-train | eval | fly (aqr_field.sweep.trials)
    params: {episodes: 300}     # every trial's parameters
    grid:                       # the trials are the product of the axes, in file order
      arm:                      # a mapping: named variants, each a dict of parameters
        scout-only: {capture_dqn: false, icm: false, aqr: false}
        +AQR: {}
      seed: [0, 1, 2]           # a list: the values of the parameter of the axis's name
    report:
      group_by: [arm]           # default: every axis but seed
      metrics: [converged_mean_aqr]   # default: every metric the trials return
      baseline: scout-only      # a ratio column per metric against this group
      plots:
        - {kind: bar, metric: converged_mean_aqr}
        - {kind: curve, file: episodes.csv, column: mean_aqr, window: 50}
    cpus_per_trial: 1           # Ray CPUs each trial asks for
    ray_start_timeout_s: 600    # how long local Ray may take to start (--ray-start-timeout)

A trial's id names its axis values (``arm=+AQR,seed=0``), which is also its folder's
name, so a rerun finds the trials it already finished.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import ConfigError
from aqr_field.yaml_depth import load_yaml

__all__ = ["TRIAL_KINDS", "PlotSpec", "ReportSpec", "SweepSpec", "Trial", "load_sweep"]

TRIAL_KINDS = ("train", "detector-train", "eval", "fly")
_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")
MAX_SWEEP_BYTES = 1 << 20  # a sweep file is a page of YAML; /dev/zero or a flood is refused


class PlotSpec(BaseModel):
    """One figure of the report."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["bar", "curve"]
    """bar: a metric per group, mean +- sd over the other axes; curve: a per-step column
    of a CSV file every trial writes, averaged over each group's trials."""
    metric: str | None = None
    """bar: the metric to draw."""
    file: str = "episodes.csv"
    """curve: the CSV in each trial folder."""
    column: str | None = None
    """curve: the CSV column to draw (one line per group)."""
    window: int = Field(1, ge=1)
    """curve: rolling-mean window, rows."""
    title: str | None = None
    xlabel: str | None = None
    """curve: the x axis's name (default: "episode" for episodes.csv, else "row")."""


class ReportSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")

    group_by: list[str] | None = None
    metrics: list[str] | None = None
    baseline: str | None = None
    """A group label (``scout-only``, or ``arm=scout-only`` with several group axes)."""
    plots: list[PlotSpec] = []


class SweepSpec(BaseModel):
    """A validated sweep file; ``trials()`` expands its grid."""

    model_config = ConfigDict(extra="forbid")

    name: str
    kind: Literal["train", "detector-train", "eval", "fly"]
    params: dict[str, Any] = {}
    grid: dict[str, list[Any] | dict[str, dict[str, Any]]] = {}
    report: ReportSpec = ReportSpec()
    cpus_per_trial: float = Field(1.0, gt=0)
    """Ray CPUs a trial asks for (one core: every trial runs torch on one thread)."""
    ray_start_timeout_s: float | None = Field(None, gt=0)
    """Seconds local Ray may take to start (default ``runner.RAY_START_TIMEOUT_S``); the
    CLI's ``--ray-start-timeout`` overrides it."""

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not _NAME.match(v):
            raise ValueError(f"{v!r}: use letters, digits and _ . + - only")
        return v

    @field_validator("grid")
    @classmethod
    def _grid(cls, grid: dict) -> dict:
        for axis, values in grid.items():
            if not _NAME.match(axis):
                raise ValueError(f"axis {axis!r}: use letters, digits and _ . + - only")
            if not values:
                raise ValueError(f"axis {axis!r} has no values")
            labels = list(values) if isinstance(values, dict) else [_label(v) for v in values]
            for label in labels:
                if not _NAME.match(label):
                    raise ValueError(f"axis {axis!r}: value {label!r} cannot name a folder")
            if len(set(labels)) != len(labels):
                raise ValueError(f"axis {axis!r} repeats a value")
        return grid

    def axes(self) -> list[str]:
        return list(self.grid)

    def group_axes(self) -> list[str]:
        if self.report.group_by is not None:
            return list(self.report.group_by)
        return [a for a in self.grid if a != "seed"]

    def trials(self) -> list[Trial]:
        """The grid's product, first axis slowest; each trial's params merged in order."""
        choices = []
        for axis, values in self.grid.items():
            if isinstance(values, dict):
                choices.append([(axis, label, dict(p or {})) for label, p in values.items()])
            else:
                choices.append([(axis, _label(v), {axis: v}) for v in values])
        out = []
        for combo in itertools.product(*choices):
            params = dict(self.params)
            labels = {}
            for axis, label, p in combo:
                params.update(p)
                labels[axis] = label
            tid = ",".join(f"{a}={v}" for a, v in labels.items()) or "trial"
            out.append(Trial(tid, labels, params))
        return out


@dataclass(frozen=True)
class Trial:
    """One cell of the grid: its id (and folder name), axis labels and merged params."""

    id: str
    labels: dict[str, str]
    params: dict[str, Any]


def _label(value: Any) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and validate a sweep file; ``ConfigError`` (one line naming the field) otherwise."""
    path = Path(path)
    try:
        data = load_yaml(read_bounded(path, MAX_SWEEP_BYTES).decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: sweep file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a sweep file") from None
    except FileRefused as err:
        raise ConfigError(f"{path}: {err}; refusing to read it as a sweep file") from None
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else err
        raise ConfigError(f"{path}: cannot read ({reason})") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid YAML (nested too deeply)") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping (name, kind, params, grid, report)")
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "sweep"
        if first["type"] == "extra_forbidden":
            raise ConfigError(f"{path}: unknown key {where!r}") from None
        msg = first["msg"].removeprefix("Value error, ")
        raise ConfigError(f"{path}: {where}: {msg}") from None
    for axis in spec.group_axes():
        if axis not in spec.grid:
            raise ConfigError(f"{path}: report.group_by: {axis!r} is not an axis of the grid")
    return spec
