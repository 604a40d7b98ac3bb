"""A finished sweep's tables and figures: every trial (CSV), groups mean +- sd (CSV, markdown).

``trials.csv`` has one row per trial (its axis labels, every metric, its code version);
``summary.csv`` and ``summary.md`` one row per group (the report's ``group_by`` axes),
each metric as mean and sd over the group's trials (population sd, n in its own
column), and with ``baseline`` a ratio of group mean to the baseline group's mean;
``summary.md`` ends with the code version(s) the trials ran on.
Plots are PNGs in ``plots/``.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from aqr_field.atomic_io import write_atomic
from aqr_field.errors import ConfigError
from aqr_field.sweep.code_version import describe
from aqr_field.sweep.runner import TrialResult
from aqr_field.sweep.spec import PlotSpec, SweepSpec

__all__ = ["Group", "groups", "write_tables", "write_plots"]


class Group:
    """The trials sharing a label on every group axis."""

    def __init__(self, label: str, results: list[TrialResult]):
        self.label, self.results = label, results

    def values(self, metric: str) -> np.ndarray:
        return np.array([r.metrics[metric] for r in self.results if metric in r.metrics], float)


def groups(spec: SweepSpec, results: Sequence[TrialResult]) -> list[Group]:
    """Groups in grid order; a label is ``value`` for one group axis, ``a=x,b=y`` for more."""
    axes = spec.group_axes()
    out: dict[str, list[TrialResult]] = {}
    for r in results:
        if len(axes) == 1:
            label = r.trial.labels[axes[0]]
        else:
            label = ",".join(f"{a}={r.trial.labels[a]}" for a in axes) or "all"
        out.setdefault(label, []).append(r)
    return [Group(k, v) for k, v in out.items()]


def _metrics(spec: SweepSpec, results: Sequence[TrialResult]) -> list[str]:
    if spec.report.metrics is not None:
        return list(spec.report.metrics)
    names: dict[str, None] = {}
    for r in results:
        names.update(dict.fromkeys(r.metrics))
    return list(names)


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "-"
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"


def _csv(rows: list[list]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue().encode()


def write_tables(spec: SweepSpec, results: Sequence[TrialResult], out: Path) -> str:
    """Write trials.csv, summary.csv and summary.md under ``out``; returns the markdown."""
    metrics = _metrics(spec, results)
    axes = spec.axes()
    rows = [["trial", *axes, *metrics, "seconds", "code_sources", "code_commit", "code_dirty"]]
    for r in results:
        code = r.code or {}
        rows.append([r.trial.id, *(r.trial.labels[a] for a in axes),
                     *(r.metrics.get(m, "") for m in metrics), round(r.seconds, 2),
                     code.get("sources", ""), code.get("commit", ""), code.get("dirty", "")])
    write_atomic(out / "trials.csv", _csv(rows))

    gs = groups(spec, results)
    base = None
    if spec.report.baseline is not None:
        base = next((g for g in gs if g.label == spec.report.baseline), None)
        if base is None:
            raise ConfigError(f"report.baseline: no group {spec.report.baseline!r} "
                              f"(groups: {', '.join(g.label for g in gs)})")
    head = ["group", "n"]
    for m in metrics:
        head += [f"{m}_mean", f"{m}_sd"] + ([f"{m}_ratio"] if base else [])
    srows = [head]
    md_head = ["group", "n", *metrics]
    md = ["| " + " | ".join(md_head) + " |", "|" + "---|" * len(md_head)]
    for g in gs:
        row: list = [g.label, len(g.results)]
        cells = [g.label, str(len(g.results))]
        for m in metrics:
            v = g.values(m)
            mean = float(v.mean()) if v.size else float("nan")
            sd = float(v.std()) if v.size else float("nan")
            row += [mean, sd]
            cell = f"{_fmt(mean)} ± {_fmt(sd)}"
            if base:
                b = base.values(m)
                ratio = mean / float(b.mean()) if b.size and b.mean() != 0 else float("nan")
                row.append(ratio)
                cell += f" (x{_fmt(ratio)})"
            cells.append(cell)
        srows.append(row)
        md.append("| " + " | ".join(cells) + " |")
    write_atomic(out / "summary.csv", _csv(srows))
    title = f"**{spec.name}**: {len(results)} trials, mean ± sd per group"
    if base:
        title += f", (x ratio to {base.label})"
    versions = list(dict.fromkeys(describe(r.code) for r in results))
    code = "\n".join(f"code: {v}" for v in versions)
    text = title + "\n\n" + "\n".join(md) + "\n\n" + code + "\n"
    write_atomic(out / "summary.md", text.encode())
    return text


def _rolling(x: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or x.size < window:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    return (c[window:] - c[:-window]) / window


def _curve(path: Path, column: str) -> np.ndarray:
    with open(path, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if column not in (reader.fieldnames or []):
            raise ConfigError(f"report.plots: {path} has no column {column!r}")
        return np.array([float(r[column]) for r in reader])


def _plot(spec: SweepSpec, plot: PlotSpec, gs: list[Group], out: Path) -> Path:
    # matplotlib loads only when a sweep draws its figures
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    if plot.kind == "bar":
        if plot.metric is None:
            raise ConfigError("report.plots: a bar plot needs 'metric'")
        means = [g.values(plot.metric).mean() for g in gs]
        sds = [g.values(plot.metric).std() for g in gs]
        ax.bar(range(len(gs)), means, yerr=sds, capsize=4, color="tab:blue", alpha=0.8)
        ax.set_xticks(range(len(gs)), [g.label for g in gs], rotation=20, ha="right")
        ax.set_ylabel(f"{plot.metric} (mean ± sd)")
        name = f"bar_{plot.metric}"
    else:
        if plot.column is None:
            raise ConfigError("report.plots: a curve plot needs 'column'")
        for g in gs:
            curves = [_curve(out / r.trial.id / plot.file, plot.column) for r in g.results]
            n = min(c.size for c in curves)
            mean = _rolling(np.mean([c[:n] for c in curves], axis=0), plot.window)
            ax.plot(np.arange(mean.size) + plot.window, mean, label=g.label)
        ax.set_xlabel(plot.xlabel or ("episode" if plot.file == "episodes.csv" else "row"))
        ax.set_ylabel(plot.column + (f" ({plot.window}-row mean)" if plot.window > 1 else ""))
        ax.legend(fontsize=8)
        name = f"curve_{Path(plot.file).stem}_{plot.column}"
    ax.set_title(plot.title or spec.name)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    path = out / "plots" / f"{name}.png"
    path.parent.mkdir(exist_ok=True)
    write_atomic(path, buf.getvalue())
    return path


def write_plots(spec: SweepSpec, results: Sequence[TrialResult], out: Path) -> list[Path]:
    gs = groups(spec, results)
    return [_plot(spec, p, gs, out) for p in spec.report.plots]
