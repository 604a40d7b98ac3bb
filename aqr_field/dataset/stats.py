"""What a dataset holds: frames per source and split, boxes per class, the AQR distribution."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from aqr_field.dataset.layout import SOURCES, SPLITS, read_index
from aqr_field.field.camera import CLASS_NAMES

__all__ = ["dataset_stats", "AQR_BIN_EDGES"]

AQR_BIN_EDGES = np.linspace(1.0, 4.0, 13)  # a positive frame scores 1..4; 0.25 wide bins


def dataset_stats(root: str | Path, records: list[dict] | None = None) -> dict:
    """Counts and the AQR histogram of the dataset at ``root``, JSON-ready.

    ``aqr_hist`` counts frames with a positive in view (AQR >= 1) in 0.25-wide bins from
    1 to 4; frames with no positive (AQR 0) are counted apart as ``no_positive``.
    ``aqr_mean_all`` averages over every frame, zeros included (the paper's per-episode
    mean over capture actions); ``aqr_mean_positive`` over frames with a positive.
    ``records``: the index, when the caller has already read it (``read_index(root)``).
    """
    if records is None:
        records = read_index(Path(root))
    boxes = Counter()
    by_source = Counter()
    by_split = Counter()
    boxes_by_source = {s: Counter() for s in SOURCES}
    for r in records:
        by_source[r.get("source")] += 1
        by_split[r.get("split")] += 1
        for name, n in (r.get("class_counts") or {}).items():
            boxes[name] += n
            boxes_by_source.setdefault(r.get("source"), Counter())[name] += n
    aqr = np.array([float(r.get("aqr") or 0.0) for r in records])
    positive = aqr[aqr > 0]
    hist, _ = np.histogram(positive, bins=AQR_BIN_EDGES)
    return {
        "root": str(root),
        "frames": len(records),
        "with_image": sum(1 for r in records if r.get("image") is not None),
        "index_only": sum(1 for r in records if r.get("image") is None),
        "projected": sum(1 for r in records if r.get("projected")),
        "frames_by_split": {s: by_split[s] for s in SPLITS},
        "frames_by_source": {s: by_source[s] for s in SOURCES},
        "boxes_by_class": {c: boxes[c] for c in CLASS_NAMES},
        "boxes_by_source": {
            s: {c: boxes_by_source[s][c] for c in CLASS_NAMES} for s in boxes_by_source
        },
        "no_positive": int((aqr == 0).sum()),
        "aqr_mean_all": float(aqr.mean()) if aqr.size else None,
        "aqr_mean_positive": float(positive.mean()) if positive.size else None,
        "aqr_quartile_cuts": (
            [float(q) for q in np.quantile(positive, [0.25, 0.5, 0.75])] if positive.size else None
        ),
        "aqr_bin_edges": [float(e) for e in AQR_BIN_EDGES],
        "aqr_hist": [int(n) for n in hist],
    }
