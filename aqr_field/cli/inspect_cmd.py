"""`aqr-fly inspect PKG`: verify a policy package and show what it would fly.

The manifest summary, the scout Q-table as a heatmap over the grid (north, or a rotated
field's rows, up; row 0 at the bottom) with the greedy action of every cell as an arrow,
the coordinator's top-K region, and the capture network's size; ``--json`` for machines,
``--png`` for a figure. Verification is ``load_package``'s: a tampered package is refused, exit 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
from rich.table import Table

from aqr_field.atomic_io import write_atomic
from aqr_field.cli.terminal import make_console
from aqr_field.errors import ConfigError
from aqr_field.policy.package import load_package

ARROWS = ("↑", "↓", "→", "←", "●")  # N, S, E, W, INSPECT


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="verify a policy package and show its Q-table, greedy actions and network",
        description="Verify a policy package (.aqrpkg) and summarise it.",
    )
    p.add_argument("package", metavar="PKG", help="policy package (.aqrpkg)")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--png", metavar="FILE", help="also write a heatmap figure (PNG)")
    p.add_argument("--public-key", metavar="PUB", help="require a valid signature by this key")
    p.add_argument("--top-k", type=int, default=5, metavar="K", help="coordinator K (default 5)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    package = load_package(args.package, public_key=args.public_key)
    n_cells = package.qtable.cols * package.qtable.rows
    if not 1 <= args.top_k <= n_cells:
        raise ConfigError(f"--top-k: {args.top_k} must be between 1 and {n_cells}")
    summary = summarise(package, args.top_k)
    if args.png:
        write_png(package, args.png, args.top_k)
    if args.json:

        print(json.dumps(summary, indent=2))
    else:
        _print_rich(package, summary)
        if args.png:
            print(f"wrote {args.png}")
    return 0


def summarise(package, top_k: int = 5) -> dict:
    """A JSON-ready description of a verified package (what ``--json`` prints)."""

    q = package.qtable
    region = q.top_k_region(top_k)
    greedy = [[q.greedy_action(r * q.cols + c) for c in range(q.cols)] for r in range(q.rows)]
    m = package.manifest
    return {
        "package": package.source,
        "signature": package.signature,
        "signer_sha256": package.signer,
        "format": m["format"],
        "format_version": m["format_version"],
        "created_utc": m["created_utc"],
        "tool": m.get("tool"),
        "packaging_command": m.get("packaging_command"),
        "training": m.get("training"),
        "field": m.get("field"),
        "members": m["members"],
        "scout": {
            "grid": {"cols": q.cols, "rows": q.rows},
            "actions": list(m["scout"].get("actions", ["N", "S", "E", "W", "INSPECT"])),
            "rows_order": "row 0 (south) first",
            "max_q": [[round(float(v), 6) for v in row] for row in q.value_grid],
            "greedy_action": greedy,
            "top_k": top_k,
            "top_k_region": dataclasses.asdict(region),
        },
        "capture": {
            "architecture": package.capture.architecture(),
            "parameters": package.capture.n_parameters,
            "deployment_epsilon": package.capture.epsilon,
            "input": m["capture"].get("input"),
        },
        "detector": _detector_summary(m),
    }


def _detector_summary(manifest: dict) -> dict | None:
    """The packaged detector: input size, classes, size and evaluation figures (or None)."""
    det = manifest.get("detector")
    if not det:
        return None
    member = manifest["members"].get(det["member"], {})
    return {
        "input_size": det["input_size"],
        "classes": det["classes"],
        "bytes": member.get("size"),
        "eval": det.get("eval"),
    }


def _detector_text(det: dict | None) -> str:
    if det is None:
        return "none (a scout.detector: model mission cannot fly this package)"
    w, h = det["input_size"]
    text = f"ONNX, input {w}x{h}, classes {', '.join(det['classes'])}, {det['bytes']:,} B"
    figures = det.get("eval")
    if isinstance(figures, dict):
        # `aqr-fly detector eval --json`: overall and positives blocks first, else any scalars
        shown = {k: figures[k] for k in ("overall", "positives")
                 if isinstance(figures.get(k), dict)}
        scalars = [(k, v) for k, v in _flat(shown or figures) if isinstance(v, (int, float))
                   and k.rsplit(".", 1)[-1] in ("ap50", "ap50_95", "precision", "recall")]
        if scalars:
            text += "; eval " + ", ".join(f"{k}={_fmt(v)}" for k, v in scalars[:8])
    else:
        text += "; no evaluation figures packaged"
    return text


def _flat(d: dict, prefix: str = ""):
    """(dotted key, value) pairs of a nested mapping, depth first."""
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _flat(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _colour(t: float) -> str:
    # lazy: matplotlib costs every command half a second; only plotting needs it
    from matplotlib import colormaps

    r, g, b, _ = colormaps["viridis"](t)
    return f"rgb({int(r * 255)},{int(g * 255)},{int(b * 255)})"


def _print_rich(package, summary: dict) -> None:

    console = make_console(highlight=False)
    m = package.manifest
    training = m.get("training") or {}
    info = Table.grid(padding=(0, 2))
    info.add_column(style="bold", no_wrap=True)
    info.add_column(overflow="fold")
    sig = package.signature
    if package.signer:
        sig += f" (key sha256:{package.signer[:16]}...)"
    info.add_row("package", f"{package.source}")
    info.add_row("format", f"{m['format']} v{m['format_version']}, created {m['created_utc']}")
    tool = m.get("tool") or {}
    info.add_row("tool", f"{tool.get('name', '?')} {tool.get('version', '?')}")
    info.add_row("signature", sig)
    info.add_row("trained by", training.get("command") or "unknown (not recorded)")
    info.add_row("packaged by", m.get("packaging_command") or "unknown")
    config = training.get("config") or {}
    if isinstance(config, dict) and config:
        keys = ("episodes", "seed", "capture_dqn", "double_dqn", "icm", "aqr")
        shown = ", ".join(f"{k}={config[k]}" for k in keys if k in config)
        info.add_row("config", shown or f"{len(config)} settings")
    metrics = training.get("final_metrics")
    if isinstance(metrics, dict) and metrics:
        scalars = [(k, v) for k, v in metrics.items() if isinstance(v, (int, float, str))]
        info.add_row("final metrics", ", ".join(f"{k}={_fmt(v)}" for k, v in scalars[:10]))
    fld = m.get("field")
    info.add_row("field", _field_text(fld))
    cap = summary["capture"]
    layers = "-".join(str(n) for n in cap["architecture"]["layers"])
    info.add_row(
        "capture net",
        f"{layers} ReLU MLP, {cap['parameters']:,} parameters, deployment epsilon "
        f"{cap['deployment_epsilon']:g}",
    )
    info.add_row("detector", _detector_text(summary["detector"]))
    members = ", ".join(
        f"{name} {meta['size']:,} B sha256:{meta['sha256'][:12]}"
        for name, meta in m["members"].items()
    )
    info.add_row("members", members)
    console.print(info)

    q = package.qtable
    grid = q.value_grid
    lo, hi = float(grid.min()), float(grid.max())
    top = set(map(tuple, summary["scout"]["top_k_region"]["cells"]))
    table = Table(
        title=f"scout Q-table {q.cols}x{q.rows}: greedy action and max_a Q "
              f"({grid_axes(package)[1]} up)",
        show_header=True,
        header_style="bold",
        box=None,
        padding=(0, 0),
    )
    table.add_column("row \\ col", justify="right", style="bold")
    shown = np.where(np.abs(grid) < 0.05, 0.0, grid)  # no "-0.0"
    width = max(len(f"{v:.1f}") for v in shown.ravel())
    for c in range(q.cols):
        table.add_column(f"{c:^{width + 3}}", justify="center")
    for r in reversed(range(q.rows)):
        cells = []
        for c in range(q.cols):
            v = float(shown[r, c])
            t = 0.5 if hi == lo else (v - lo) / (hi - lo)
            fg = "black" if t > 0.55 else "white"
            mark = "*" if (c, r) in top else " "
            arrow = ARROWS[q.greedy_action(r * q.cols + c)]
            style = f"{'bold ' if mark == '*' else ''}{fg} on {_colour(t)}"
            cells.append(f"[{style}] {arrow}{v:>{width}.1f}{mark}[/]")
        table.add_row(f"{r}", *cells)
    console.print(table)
    region = summary["scout"]["top_k_region"]
    console.print(
        f"greedy action ↑ N  ↓ S  → E  ← W  ● INSPECT; * top-{summary['scout']['top_k']} cell\n"
        f"colour: max_a Q from {lo:.2f} (dark) to {hi:.2f} (bright)"
    )
    console.print(
        f"top-{summary['scout']['top_k']} region: cols {region['col_min']}..{region['col_max']}, "
        f"rows {region['row_min']}..{region['row_max']} "
        f"(normalised u {region['u0']:.2f}-{region['u1']:.2f}, "
        f"v {region['v0']:.2f}-{region['v1']:.2f})"
    )


def _fmt(v: object) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _field_text(fld: dict | None) -> str:
    if not fld:
        return "not tied to a field (fly it on any grid of the same shape)"
    spec = fld.get("field", {})
    if "bounds" in spec:
        b = spec["bounds"]
        where = (f"lat {b['lat_min']}..{b['lat_max']}, lon {b['lon_min']}..{b['lon_max']}")
    elif "corner" in spec:
        where = (f"corner {spec['corner']['lat']}, {spec['corner']['lon']}, heading "
                 f"{spec.get('heading_deg')} deg, {spec.get('width_m')} x {spec.get('length_m')} m")
    else:
        where = "?"
    return f"mission {fld.get('mission')}: {where}"


def grid_axes(package) -> tuple[str, str]:
    """Which way the grid's columns and rows run on the ground (north and east on a lat/lon
    box, or when the package records no field; the rows' bearings on a rotated field,
    whose columns are not east)."""
    fld = (package.manifest.get("field") or {}).get("field") or {}
    heading = float(fld.get("heading_deg") or 0.0) % 360.0
    if heading == 0.0:
        return "east", "north"
    return (f"across the rows, bearing {(heading + 90.0) % 360.0:g} deg",
            f"along the rows, bearing {heading:g} deg")


def write_png(package, path: str, top_k: int = 5) -> None:
    """Heatmap of max_a Q with greedy arrows and the top-K region (matplotlib, Agg)."""

    # lazy: matplotlib costs every command half a second; only plotting needs it
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle


    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ConfigError(f"--png {out}: the figure name must end in .png")
    if not out.parent.is_dir():
        raise ConfigError(f"--png {out}: folder {out.parent} does not exist")
    q = package.qtable
    # at least 5 in wide: a 2-column table's figure cut its own title and legend off
    fig, ax = plt.subplots(figsize=(max(5.0, 1.0 + 0.6 * q.cols), 0.8 + 0.6 * q.rows), dpi=120)
    im = ax.imshow(q.value_grid, origin="lower", cmap="viridis")
    fig.colorbar(im, ax=ax, label="max_a Q")
    dirs = ((0, 0.35), (0, -0.35), (0.35, 0), (-0.35, 0))
    for r in range(q.rows):
        for c in range(q.cols):
            a = q.greedy_action(r * q.cols + c)
            if a == 4:
                ax.plot(c, r, "o", color="white", markersize=5, markeredgecolor="black")
            else:
                dx, dy = dirs[a]
                ax.annotate(
                    "",
                    xy=(c + dx, r + dy),
                    xytext=(c - dx, r - dy),
                    arrowprops={"arrowstyle": "->", "color": "white", "lw": 1.2},
                )
    region = q.top_k_region(top_k)
    ax.add_patch(
        Rectangle(
            (region.col_min - 0.5, region.row_min - 0.5),
            region.col_max - region.col_min + 1,
            region.row_max - region.row_min + 1,
            fill=False,
            edgecolor="red",
            lw=2,
            label=f"top-{top_k} region (dashed: its {top_k} cells)",
        )
    )
    for c, r in region.cells:  # the K cells themselves, inside their bounding box
        ax.add_patch(Rectangle((c - 0.46, r - 0.46), 0.92, 0.92, fill=False, edgecolor="red",
                               lw=1, ls="--"))
    ax.set_xticks(range(q.cols))
    ax.set_yticks(range(q.rows))
    col_axis, row_axis = grid_axes(package)
    ax.set_xlabel(f"column ({col_axis} →)")
    ax.set_ylabel(f"row ({row_axis} ↑)")
    ax.set_title(f"{Path(package.source).name}: scout greedy policy")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=8, frameon=False)
    fig.tight_layout()
    png = io.BytesIO()
    try:
        fig.savefig(png, format="png")
    finally:
        plt.close(fig)
    write_atomic(out, png.getvalue())
