"""PNG plots of a run: learning curves, the scout Q-table's value, detector training curves."""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from aqr_field.atomic_io import write_atomic  # noqa: E402
from aqr_field.policy.qtable import ScoutQTable  # noqa: E402
from aqr_field.training.run import EpisodeRecord  # noqa: E402

__all__ = [
    "plot_detector_curves",
    "plot_learning_curves",
    "plot_qtable_heatmap",
    "qtable_heatmap_png",
    "rolling_mean",
]


def _png(fig) -> bytes:
    """The figure as PNG bytes (110 dpi); the figure is closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def rolling_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` samples (shorter at the start)."""
    x = np.asarray(x, dtype=float)
    c = np.cumsum(np.concatenate([[0.0], x]))
    i = np.arange(1, x.size + 1)
    lo = np.maximum(0, i - window)
    return (c[i] - c[lo]) / (i - lo)


def plot_learning_curves(records: Sequence[EpisodeRecord], path: Path, window: int = 50) -> None:
    """Detection rate, mean capture AQR, dataset yield, curiosity and epsilon per episode."""
    ep = np.array([r.episode for r in records])
    panels = [
        ("detection rate", [r.detection_rate for r in records], None),
        ("mean capture AQR", [r.mean_aqr for r in records], (0, 4)),
        ("dataset yield (frames)", [r.dataset_yield for r in records], None),
        ("mean intrinsic reward", [r.mean_intrinsic for r in records], None),
    ]
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(8, 11), sharex=True)
    for ax, (title, y, ylim) in zip(axes, panels, strict=False):
        ax.plot(ep, y, color="0.8", lw=0.6, label="episode")
        ax.plot(ep, rolling_mean(np.array(y), window), color="C0", label=f"{window}-episode mean")
        ax.set_ylabel(title)
        if ylim:
            ax.set_ylim(*ylim)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=8)
    axes[-1].plot(ep, [r.epsilon for r in records], label="scout epsilon")
    axes[-1].plot(ep, [r.capture_epsilon for r in records], label="capture epsilon")
    axes[-1].set_ylabel("epsilon")
    axes[-1].set_xlabel("episode")
    axes[-1].legend(fontsize=8)
    axes[-1].grid(alpha=0.3)
    fig.tight_layout()
    write_atomic(path, _png(fig))


def plot_qtable_heatmap(
    qtable: ScoutQTable, path: Path, width_m: float | None = None, length_m: float | None = None
) -> None:
    """Write :func:`qtable_heatmap_png` to ``path`` (atomically)."""
    write_atomic(path, qtable_heatmap_png(qtable, width_m, length_m))


def qtable_heatmap_png(
    qtable: ScoutQTable, width_m: float | None = None, length_m: float | None = None
) -> bytes:
    """``max_a Q`` per cell over the field (col 0 west, row 0 south), greedy action marked."""
    grid = qtable.value_grid
    extent = (0, width_m or qtable.cols, 0, length_m or qtable.rows)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    im = ax.imshow(grid, origin="lower", extent=extent, cmap="viridis", aspect="auto")
    arrows = {0: (0, 1), 1: (0, -1), 2: (1, 0), 3: (-1, 0)}
    cw, cl = (extent[1] / qtable.cols), (extent[3] / qtable.rows)
    for s in range(qtable.rows * qtable.cols):
        row, col = divmod(s, qtable.cols)
        x, y = (col + 0.5) * cw, (row + 0.5) * cl
        a = qtable.greedy_action(s)
        if a in arrows:
            dx, dy = arrows[a]
            ax.annotate("", (x + 0.3 * cw * dx, y + 0.3 * cl * dy), (x, y),
                        arrowprops={"arrowstyle": "->", "color": "w", "lw": 0.8})
        else:
            ax.plot(x, y, "o", ms=3, color="w")  # INSPECT
    top = qtable.top_k_region(5)
    ax.add_patch(plt.Rectangle((top.u0 * extent[1], top.v0 * extent[3]),
                               (top.u1 - top.u0) * extent[1], (top.v1 - top.v0) * extent[3],
                               fill=False, ec="r", lw=1.5, label="top-5 capture region"))
    ax.set_xlabel("u across rows (m)" if width_m else "column")
    ax.set_ylabel("v along rows (m)" if length_m else "row")
    ax.set_title("scout Q-table: max_a Q per cell, greedy action (o = INSPECT)")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=ax, label="max_a Q")
    fig.tight_layout()
    return _png(fig)


def plot_detector_curves(records: Sequence, path: Path) -> None:
    """Training losses and val mAP / precision / recall per epoch.

    ``records`` are ``aqr_field.training.detector_train.EpochRecord`` (read by field, so
    this module does not import torch).
    """
    ep = [r.epoch for r in records]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    top.plot(ep, [r.loss for r in records], label="total")
    top.plot(ep, [r.heat_loss for r in records], label="heatmap (focal)")
    top.plot(ep, [r.box_loss for r in records], label="box (L1)")
    top.set_ylabel("train loss")
    top.set_yscale("log")
    top.legend(fontsize=8)
    top.grid(alpha=0.3)
    for name, label in (("val_map50", "mAP@0.5"), ("val_map50_95", "mAP@0.5:0.95"),
                        ("val_precision", "precision @ conf"), ("val_recall", "recall @ conf")):
        bottom.plot(ep, [getattr(r, name) for r in records], marker=".", label=label)
    bottom.set_ylim(0, 1)
    bottom.set_ylabel("val")
    bottom.set_xlabel("epoch")
    bottom.legend(fontsize=8, loc="lower right")
    bottom.grid(alpha=0.3)
    fig.tight_layout()
    write_atomic(path, _png(fig))
