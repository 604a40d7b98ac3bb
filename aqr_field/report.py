"""One self-contained HTML page about a mission run or a training run.

Everything is inside the file (plots as base64 PNG, inline CSS, no script, no link), so
it can be mailed, archived or opened on a field laptop without network. The page is
made from whatever the run folder holds and says what it could not find:

* mission run (``aqr-fly rehearse`` / ``fly``): ``journal.jsonl`` (events),
  ``telemetry.csv`` (per-vehicle samples, truth columns in simulation), ``dataset/``
  (YOLO frames), ``summary.json``, and the mission (``mission.yaml`` in the folder or
  the path ``summary.json`` names) for the field grid;
* training run (``aqr-fly train``): ``episodes.csv``, ``qtable.json``, ``metrics.json``,
  ``plots/*.png``.

Plots use matplotlib's object API on the Agg canvas (no pyplot state, no display).
"""

from __future__ import annotations

import base64
import csv
import functools
import html
import io
import json
import math
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from rich.text import Text

from aqr_field.atomic_io import write_atomic
from aqr_field.dataset.layout import read_index
from aqr_field.dataset.preview import contact_sheet, pick_frames
from aqr_field.dataset.stats import dataset_stats
from aqr_field.errors import AqrError
from aqr_field.export.formats import rows_of
from aqr_field.export.plant_list import PlantList, plant_list
from aqr_field.flight.journal import read_journal
from aqr_field.flight.run_summary import summary_table
from aqr_field.mission import load_mission
from aqr_field.perception.map_files import DETECTIONS_FILE, TRUTH_FILE, read_points
from aqr_field.policy.package import load_package
from aqr_field.policy.qtable import ScoutQTable

__all__ = ["write_report", "build_report", "REPORT_NAME"]

REPORT_NAME = "report.html"
_VEHICLE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")
_KEY_EPISODE_COLUMNS = ("detection_rate", "mean_aqr", "dataset_yield", "scout_reward", "epsilon")
_SOURCE_MARKERS = {"scout": ("s", "tab:blue"), "capture": ("o", "tab:red"), "orbit": ("*", "gold")}

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:1.2rem auto;
max-width:1360px;color:#1d2327;background:#fafaf7;padding:0 1rem}
.glance{font-size:1.15rem;margin:.3rem 0 1rem}
.lead{display:grid;grid-template-columns:minmax(0,5fr) minmax(0,6fr);gap:1rem;
align-items:start}.plants{max-height:78vh;overflow:auto}
.plants table{display:table;width:100%}.plants td{vertical-align:middle}
.plants img{width:112px;border:0}.plants td,.plants th{font-size:.85rem}
.nowrap{white-space:nowrap}.diseased{color:#b45f06}.dead{color:#7f6000}
@media print{.lead{display:block}.plants{max-height:none;overflow:visible}
body{max-width:none;background:#fff}tr{break-inside:avoid}}
h1{margin-bottom:.2rem}h2{margin-top:2.2rem;border-bottom:2px solid #7a9e3d;padding-bottom:.2rem}
.sub{color:#5b6770}.missing{color:#8a5a00;background:#fff4d6;padding:.4rem .7rem;border-radius:4px}
table{border-collapse:collapse;margin:.5rem 0;display:block;overflow-x:auto;max-width:100%}
td,th{border:1px solid #d5d9dc;padding:.25rem .6rem;
text-align:left;font-size:.92rem}th{background:#eef2e6}img{max-width:100%;height:auto;
border:1px solid #d5d9dc;background:#fff}figure{margin:1rem 0}
figcaption{color:#5b6770;font-size:.9rem}
"""


# -- reading -----------------------------------------------------------------------------


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        return None


def _read_csv(path: Path) -> dict[str, np.ndarray | list[str]]:
    """Columns of a CSV: numeric columns as float arrays (blank = NaN), others as strings."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    cols: dict = {}
    for key in rows[0]:
        values = [r.get(key) or "" for r in rows]
        try:
            cols[key] = np.array([float(v) if v.strip() else math.nan for v in values])
        except ValueError:
            cols[key] = values
    return cols


# -- figures -----------------------------------------------------------------------------


def _figure(width=7.5, height=4.2):
    # lazy: matplotlib costs every command half a second; only plotting needs it
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=110, layout="constrained")


def _png_tag(fig_or_png, caption: str) -> str:
    if isinstance(fig_or_png, bytes):
        png = fig_or_png
    else:
        buf = io.BytesIO()
        fig_or_png.savefig(buf, format="png")
        png = buf.getvalue()
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{html.escape(caption)}</figcaption></figure>"
    )


def _missing(text: str) -> str:
    return f'<p class="missing">{html.escape(text)}</p>'


def _table(rows: list[tuple], header: tuple | None = None) -> str:
    out = ["<table>"]
    if header:
        out.append("<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>")
    for row in rows:
        out.append("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in row) + "</tr>")
    out.append("</table>")
    return "".join(out)


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if v is None:
        return "-"
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}"
    if isinstance(v, (dict, list)) and not v:
        return "none"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items())
    if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, list) and all(isinstance(x, str) for x in v):
        return ", ".join(v)
    if isinstance(v, list):
        text = json.dumps(v)
        return text if len(text) < 120 else text[:117] + "..."
    return str(v)


# metrics the trainer stores as (mean, sd) pairs (training.metrics.phase_table)
MEAN_SD_COLUMNS = ("detection_pct", "aqr")
WIDE_COLUMNS = 6  # a per-entry table wider than this is shown turned, one row per field


def _cell(column: str, value) -> object:
    pair = isinstance(value, (list, tuple)) and len(value) == 2
    if column in MEAN_SD_COLUMNS and pair and all(isinstance(x, (int, float)) for x in value):
        return f"{value[0]:.2f} ± {value[1]:.2f}"
    return value


# -- the run ----------------------------------------------------------------------------


class _Run:
    """What a run folder holds, each piece read once and None when absent or unreadable."""

    def __init__(self, root: Path, mission=None):
        self.root = root
        self.missing: list[str] = []
        self.summary = self._get("summary.json", _read_json)
        self.journal = self._get("journal.jsonl", read_journal) or []
        self.telemetry = self._get("telemetry.csv", _read_csv)
        self.episodes = self._get("episodes.csv", _read_csv)
        self.metrics = self._get("metrics.json", _read_json)
        self.dataset = root / "dataset" if (root / "dataset" / "index.jsonl").exists() else None
        self.mission = self._load_mission(mission)
        self.grid = self.mission.grid_map() if self.mission is not None else None
        self.qtable = self._qtable()

    def _get(self, name: str, reader: Callable):
        path = self.root / name
        if not path.exists():
            return None
        try:
            return reader(path)
        except (OSError, ValueError, UnicodeDecodeError) as err:
            self.missing.append(f"{name} is unreadable ({err})")
            return None

    @property
    def is_mission(self) -> bool:
        return bool(self.journal) or self.telemetry is not None

    @property
    def is_training(self) -> bool:
        return self.episodes is not None or self.metrics is not None

    def _mission_file(self) -> Path | None:
        if (self.root / "mission.yaml").exists():
            return self.root / "mission.yaml"
        s = self.summary if isinstance(self.summary, dict) else {}
        for key in ("mission_file", "mission_path", "mission"):
            value = s.get(key)
            if isinstance(value, str) and value.endswith((".yaml", ".yml")):
                path = Path(value)
                path = path if path.is_absolute() else self.root / path
                if path.exists():
                    return path
        return None

    def _load_mission(self, mission):
        """The run's Mission: given by the caller (object or path), else found beside the run."""
        if mission is not None and not isinstance(mission, (str, Path)):
            return mission
        path = Path(mission) if mission is not None else self._mission_file()
        if path is None:
            return None

        try:
            return load_mission(path)
        except AqrError as err:
            self.missing.append(f"mission {path} could not be read ({err})")
            return None

    def _qtable(self):
        """The scout Q-table: the run's qtable.json, else the mission's policy package's."""

        path = self.root / "qtable.json"
        if path.exists():
            try:
                return ScoutQTable.load(path)
            except AqrError as err:
                self.missing.append(f"qtable.json could not be read ({err})")
                return None
        package = self.mission.policy_path if self.mission is not None else None
        if package is not None and package.exists():

            try:
                return load_package(package).qtable
            except AqrError as err:
                self.missing.append(f"policy {package} could not be read ({err})")
        return None

    @functools.cached_property
    def records(self) -> list[dict]:
        """The dataset's index records (read on first use; empty without a dataset)."""
        if self.dataset is None:
            return []

        return read_index(self.dataset)

    def events(self, ev: str) -> list[dict]:
        return [e for e in self.journal if e.get("ev") == ev]


# -- sections ----------------------------------------------------------------------------


def _document_tables(doc: dict, title: str) -> str:
    """A key/value table of ``doc``; each dict value becomes a table of its own: a plain
    one (the sim settings) as key/value rows, a dict of dicts (per vehicle, per training
    phase) with one row per entry, or one column per entry when it is wide."""
    rows, nested = [], []
    for key, value in doc.items():
        if isinstance(value, dict) and value and all(isinstance(v, dict) for v in value.values()):
            columns = list(dict.fromkeys(k for v in value.values() for k in v))
            # a column repeating the entry's own name (a phase's "phase") says nothing new
            columns = [c for c in columns if any(v.get(c) != name for name, v in value.items())]
            if len(columns) > WIDE_COLUMNS and len(value) < len(columns):
                table_rows = [(c, *(_cell(c, v.get(c, "")) for v in value.values()))
                              for c in columns]
                nested.append(_table(table_rows, (key, *value)))
            else:
                table_rows = [(name, *(_cell(c, v.get(c, "")) for c in columns))
                              for name, v in value.items()]
                nested.append(_table(table_rows, (key, *columns)))
        elif isinstance(value, dict) and value:
            nested.append(_table(list(value.items()), (key, "value")))
        else:
            rows.append((key, value))
    return _table(rows, (title, "value")) + "".join(nested)


def _section_summary(run: _Run) -> str:
    parts = []
    if run.is_mission:
        parts.append(_section_flight_summary(run))
    elif isinstance(run.summary, dict):
        parts.append(_document_tables(run.summary, "summary"))
    if isinstance(run.metrics, dict):
        parts.append(_document_tables(run.metrics, "metric"))
    return "".join(parts)


def _draw_grid(ax, grid) -> None:
    corners_u = [0, grid.width_m, grid.width_m, 0, 0]
    corners_v = [0, 0, grid.length_m, grid.length_m, 0]
    e, n = grid.field_to_enu(np.array(corners_u, float), np.array(corners_v, float))
    ax.plot(e, n, color="black", lw=1.4)
    for c in range(1, grid.cols):
        u = c * grid.cell_width_m
        e, n = grid.field_to_enu(np.array([u, u]), np.array([0.0, grid.length_m]))
        ax.plot(e, n, color="grey", lw=0.5)
    for r in range(1, grid.rows):
        v = r * grid.cell_length_m
        e, n = grid.field_to_enu(np.array([0.0, grid.width_m]), np.array([v, v]))
        ax.plot(e, n, color="grey", lw=0.5)


def _draw_region(ax, grid, event: dict) -> None:
    region = event.get("region", event)  # the coordinator nests the box under "region"
    keys = ("u0", "v0", "u1", "v1")
    if not all(isinstance(region.get(k), (int, float)) for k in keys):
        return
    u0, v0, u1, v1 = (float(region[k]) for k in keys)
    u = np.array([u0, u1, u1, u0, u0]) * grid.width_m
    v = np.array([v0, v0, v1, v1, v0]) * grid.length_m
    e, n = grid.field_to_enu(u, v)
    label = f"capture region ({event.get('source') or 'top-K'})"
    ax.plot(e, n, color="red", lw=2, label=label)


def _section_field(run: _Run) -> str:
    if not run.is_mission:
        return ""
    notes = []
    fig = _figure(7.5, 6.5)
    ax = fig.add_subplot()
    if run.grid is not None:
        _draw_grid(ax, run.grid)
        for region in run.events("region")[-1:]:
            _draw_region(ax, run.grid, region)
    else:
        notes.append("no mission file in the run folder: the field grid is not drawn")
    t = run.telemetry
    if t and "vehicle" in t:
        vehicles = sorted(set(t["vehicle"]))
        for k, name in enumerate(vehicles):
            sel = np.array([v == name for v in t["vehicle"]])
            colour = _VEHICLE_COLOURS[k % len(_VEHICLE_COLOURS)]
            ax.plot(
                t["filt_e_m"][sel],
                t["filt_n_m"][sel],
                color=colour,
                lw=1.2,
                label=f"{name} (filtered)",
                zorder=2 + 1 / max(1, sel.sum()),  # the shorter track on top, still visible
            )
            if "true_e_m" in t and np.isfinite(t["true_e_m"][sel]).any():
                ax.plot(
                    t["true_e_m"][sel],
                    t["true_n_m"][sel],
                    color=colour,
                    lw=0.7,
                    ls="--",
                    alpha=0.7,
                    label=f"{name} (true)",
                )
    else:
        notes.append("telemetry.csv is missing: no flight paths")
    detections = run.events("detection")
    if detections:
        enu = np.array([d["enu"][:2] for d in detections if d.get("enu")], float).reshape(-1, 2)
        sizes = [12 * len(d.get("plants", [])) for d in detections if d.get("enu")]
        ax.scatter(
            enu[:, 0],
            enu[:, 1],
            s=sizes,
            facecolors="none",
            edgecolors="crimson",
            label=f"detections ({sum(len(d.get('plants', [])) for d in detections)} plants)",
        )
    # the planner's tour: visits in the order flown (each drone), and the last plan's rest
    visits = run.events("visit_start")
    for k, name in enumerate(sorted({v["vehicle"] for v in visits})):
        flown = np.array([v["pose"][:2] for v in visits if v["vehicle"] == name], float)
        colour = _VEHICLE_COLOURS[(k + 1) % len(_VEHICLE_COLOURS)]
        ax.plot(flown[:, 0], flown[:, 1], "-o", color=colour, ms=4, lw=1.6, zorder=5,
                label=f"{name}: tour flown ({len(flown)} visits)")
        last = [t for t in run.events("tour") if t["vehicle"] == name and t.get("points")]
        if last:
            rest = np.array([flown[-1], *[p[:2] for p in last[-1]["points"][1:]]], float)
            ax.plot(rest[:, 0], rest[:, 1], ":", color=colour, lw=1.0, zorder=5,
                    label=f"{name}: last plan, not flown")
    orbits = [o["centre"][:2] for o in run.events("orbit_start") if o.get("centre")]
    orbits += [v["pose"][:2] for v in visits if v.get("orbit_waypoints")]
    if orbits:
        c = np.array(orbits, float)
        ax.scatter(
            c[:, 0],
            c[:, 1],
            marker="o",
            s=120,
            facecolors="none",
            edgecolors="gold",
            linewidths=1.5,
            label=f"orbits ({len(orbits)})",
            zorder=4,
        )
    if run.dataset is not None:
        records = run.records
        for source, (marker, colour) in _SOURCE_MARKERS.items():
            pts = [r["pose"] for r in records if r.get("source") == source and r.get("pose")]
            if pts and source != "scout":
                ax.scatter(
                    [p["east_m"] for p in pts],
                    [p["north_m"] for p in pts],
                    marker=marker,
                    s=18,
                    color=colour,
                    edgecolors="black",
                    linewidths=0.3,
                    label=f"{source} frames ({len(pts)})",
                    zorder=3,
                )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    body = _png_tag(
        fig,
        "The field, its scout grid, the drones' paths, detections, the capture tour, "
        "capture and orbit frames (ENU metres from the field origin).",
    )
    return body + "".join(_missing(n) for n in notes)


def _plants_of(run: _Run) -> PlantList | str:
    """The sick-plant list (``aqr-fly export``'s), or why there is none."""
    try:
        return plant_list(run.root)
    except AqrError as err:
        return str(err)


def _glance(run: _Run, plants: PlantList | str) -> str:
    """One sentence: what was found and whether the drones are down and inside the fence."""
    words = []
    if isinstance(plants, PlantList):
        n = {c: sum(p.class_name == c for p in plants.plants) for c in ("diseased", "dead")}
        words.append(f"{len(plants.plants)} sick plants mapped ({n['diseased']} diseased, "
                     f"{n['dead']} dead)")
    vehicles = run.summary.get("vehicles") if isinstance(run.summary, dict) else None
    if isinstance(vehicles, dict) and vehicles:
        down = all(v.get("landed") and v.get("inside_fence") for v in vehicles.values())
        words.append("every drone landed inside the fence" if down else
                     "NOT every drone is known landed inside the fence: see the summary")
    return f'<p class="glance">{html.escape("; ".join(words))}.</p>' if words else ""


def _crew_map(run: _Run, plants: PlantList) -> str:
    """The sick plants by row and plant number: the map a crew walks the field with."""
    g, pl = plants.grid, plants.planting
    fig = _figure(6.4, min(9.0, max(3.0, 5.6 * g.length_m / g.width_m + 1.2)))
    ax = fig.add_subplot()
    ax.plot([0, g.width_m, g.width_m, 0, 0], [0, 0, g.length_m, g.length_m, 0], color="black",
            lw=1.2)
    for row in range(1, pl.rows + 1):
        u, _ = pl.position(row, 1)
        ax.plot([u, u], [0, g.length_m], color="#cfd8c0", lw=0.6, zorder=1)
    for cls, (colour, _) in _CLASS_STYLE.items():
        sel = [p for p in plants.plants if p.class_name == cls]
        if sel:
            u, v = g.enu_to_field(np.array([p.east_m for p in sel]),
                                  np.array([p.north_m for p in sel]))
            ax.scatter(u, v, s=26, color=colour, edgecolors="black", linewidths=0.3,
                       label=f"{cls} ({len(sel)})", zorder=3)
    step = 5 if pl.rows > 12 else 1
    rows = list(range(1, pl.rows + 1, step))
    ax.set_xticks(pl.position(np.array(rows), 1)[0], [str(r) for r in rows])
    marks = list(range(1, pl.plants_per_row + 1, 10 if pl.plants_per_row > 25 else 1))
    ax.set_yticks(pl.position(1, np.array(marks))[1], [str(m) for m in marks])
    ax.set_xlabel(f"row ({pl.row_spacing_m:g} m apart; row 1 on the field's origin edge)")
    ax.set_ylabel(f"plant along the row ({pl.plant_spacing_m:g} m apart)")
    ax.set_aspect("equal", adjustable="box")
    ax.legend(fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.01), ncol=2, frameon=False)
    return _png_tag(fig, "Sick plants by row and plant number (the field seen from above, "
                         "rows upright).")


@functools.cache
def _thumbnail(path: Path) -> str | None:
    """A frame as a small base64 JPEG ``img`` tag (None if unreadable)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return None
    h, w = image.shape[:2]
    small = cv2.resize(image, (256, max(1, round(256 * h / w))), interpolation=cv2.INTER_AREA)
    ok, jpg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 70])
    if not ok:
        return None
    return f'<img alt="" src="data:image/jpeg;base64,{base64.b64encode(jpg).decode()}">'


def _plant_table(run: _Run, plants: PlantList) -> str:
    """The sick-plant list: row, plant, class, confidence, photos; best photo as thumbnail."""
    if not plants.plants:
        return "<p>No sick plant was mapped.</p>"
    out = ['<div class="plants"><table><tr><th>row</th><th>plant</th><th>class</th>'
           '<th>confi&shy;dence</th><th>best photo</th><th>lat, lon</th><th>id</th></tr>']
    for plant, row in zip(plants.plants, rows_of(plants.plants), strict=True):
        best = next((f for f in plant.frames if f.image), None)
        thumb = _thumbnail(run.root / "dataset" / best.image) if best and run.dataset else None
        count = f"{len(plant.frames)} photo{'s' if len(plant.frames) != 1 else ''}"
        photo = (f'<span title="{html.escape(best.frame_id)}">{thumb}</span><br>'
                 f"AQR {best.aqr:.2f}, {count}" if thumb else
                 (count if plant.frames else "not photographed"))
        out.append(
            f"<tr><td>{plant.row}</td><td>{plant.plant}</td>"
            f'<td class="{plant.class_name}">{plant.class_name}</td>'
            f"<td>{plant.confidence:.0%}</td><td>{photo}</td>"
            f'<td>{row["lat"]:.6f},<br>{row["lon"]:.6f}</td>'
            f"<td>{plant.label}</td></tr>")
    out.append("</table></div>")
    return "".join(out)


def _section_lead(run: _Run) -> str:
    """The first screen: the crew's map beside the sick-plant list."""
    if not run.is_mission:
        return ""
    plants = _plants_of(run)
    if not isinstance(plants, PlantList):
        return _glance(run, plants) + _missing(f"no sick-plant list: {plants}")
    return (_glance(run, plants) + '<div class="lead"><div>' + _crew_map(run, plants)
            + "</div><div>" + _plant_table(run, plants)
            + "<p class=\"sub\">The same list as a file: <code>aqr-fly export RUN_DIR "
              "--format csv|kml|gpkg|geojson</code>.</p></div></div>")


def _section_flight_summary(run: _Run) -> str:
    """The run's figures in plain words (the table ``fly`` / ``rehearse`` print at the end)."""
    if not isinstance(run.summary, dict):
        return _missing("summary.json is missing: the run may have been interrupted.")
    try:
        table = summary_table(run.summary)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        return _missing(f"summary.json is not a flight summary ({type(err).__name__}: {err})")
    label, value = table.columns[:2]
    rows = [(Text.from_markup(str(a)).plain, Text.from_markup(str(b)).plain)
            for a, b in zip(label.cells, value.cells, strict=True)]
    return _table(rows)


_CLASS_STYLE = {  # class -> (colour, marker size) on the detection map
    "healthy": ("#6aa84f", 4),
    "diseased": ("#e69138", 22),
    "dead": ("#7f6000", 22),
}


def _section_detection_map(run: _Run) -> str:
    """``detections.geojson`` drawn over the field, the truth (``plants.geojson``) beside it."""
    det_path, truth_path = run.root / DETECTIONS_FILE, run.root / TRUTH_FILE
    if not run.is_mission or not det_path.exists():
        return ""
    if run.grid is None:
        return _missing(f"no mission file in the run folder: {DETECTIONS_FILE} is not drawn")
    panels = [("mapped by the scout", det_path)]
    if truth_path.exists():
        panels.append(("truth (simulation)", truth_path))
    fig = _figure(5.0 * len(panels) + 1.5, 5.0)
    for k, (title, path) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        _draw_grid(ax, run.grid)
        try:
            enu, classes = read_points(path, run.grid)
        except AqrError as err:
            return _missing(str(err))
        names = np.asarray(classes)
        for cls, (colour, size) in _CLASS_STYLE.items():
            sel = names == cls
            if sel.any():
                ax.scatter(enu[sel, 0], enu[sel, 1], s=size, color=colour,
                           label=f"{cls} ({int(sel.sum())})", zorder=3)
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.legend(fontsize=7, loc="upper right")
    fig.axes[0].set_ylabel("north (m)")
    caption = (f"The scout's plant map ({DETECTIONS_FILE}: one point per plant, class by "
               "vote over its views)")
    if len(panels) == 2:
        caption += f" beside the simulated truth ({TRUTH_FILE})"
    return _png_tag(fig, caption + "; both open in QGIS.")


def detection_curve(events: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Scout step index and positives found so far at each step, from a run's journal:
    the oracle's ``detection`` events and a camera scout's ``mapped`` (newly positive)."""
    steps = [e for e in events if e.get("ev") == "scout_step"]
    times = np.array([float(s.get("time_s", math.nan)) for s in steps])
    index = np.array([int(s.get("index", k)) for k, s in enumerate(steps)])
    found = np.zeros(len(steps))
    for d in events:
        if d.get("ev") in ("detection", "mapped"):
            k = np.searchsorted(times, float(d.get("time_s", math.inf)), side="left")
            if k < len(found):
                found[k] += len(d.get("plants", []))
    return index, np.cumsum(found)


def _section_detection_curve(run: _Run) -> str:
    steps = run.events("scout_step")
    if run.is_mission and steps:
        index, found = detection_curve(run.journal)
        fig = _figure()
        ax = fig.add_subplot()
        ax.step(index, found, where="post", color="tab:red")
        ax.set_xlabel("scout step")
        ax.set_ylabel("sick plants found so far")
        ax.grid(alpha=0.3)
        return _png_tag(fig, "Sick plants found as the scout flew its route (step by step).")
    if run.is_mission:
        return _missing("no scout_step events in journal.jsonl: no detection curve")
    return ""


def _section_kf(run: _Run) -> str:
    t = run.telemetry
    if not run.is_mission:
        return ""
    if not t or "true_e_m" not in t or not np.isfinite(t["true_e_m"]).any():
        return _missing("telemetry has no ground-truth columns (a real flight): no KF error plot")
    fig = _figure()
    ax = fig.add_subplot()
    rows = []
    for k, name in enumerate(sorted(set(t["vehicle"]))):
        sel = np.array([v == name for v in t["vehicle"]])
        colour = _VEHICLE_COLOURS[k % len(_VEHICLE_COLOURS)]
        time = t["time_s"][sel]
        kf = np.hypot(
            t["filt_e_m"][sel] - t["true_e_m"][sel], t["filt_n_m"][sel] - t["true_n_m"][sel]
        )
        ax.plot(time, kf, color=colour, lw=1.2, label=f"{name}: filtered")
        gps = np.full_like(kf, math.nan)
        if "gps_e_m" in t:
            gps = np.hypot(
                t["gps_e_m"][sel] - t["true_e_m"][sel], t["gps_n_m"][sel] - t["true_n_m"][sel]
            )
            ax.plot(time, gps, color=colour, lw=0.6, alpha=0.5, label=f"{name}: raw GPS")
        rows.append((name, np.sqrt(np.nanmean(kf**2)), np.sqrt(np.nanmean(gps**2))))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("horizontal position error (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _png_tag(fig, "Kalman-filter position error against the simulator's truth.") + _table(
        rows, ("vehicle", "KF RMS error (m)", "raw GPS RMS error (m)")
    )


def _section_dataset(run: _Run) -> str:
    if run.dataset is None:
        return (
            _missing("no dataset/ folder (or its index.jsonl) in the run") if run.is_mission else ""
        )

    s = dataset_stats(run.dataset, run.records)
    parts = [
        _table(
            [
                ("frames", s["frames"]),
                ("with image / index-only", f"{s['with_image']} / {s['index_only']}"),
                ("train / val", f"{s['frames_by_split']['train']} / {s['frames_by_split']['val']}"),
                *((f"frames from {k}", v) for k, v in s["frames_by_source"].items()),
                *((f"{k} boxes", v) for k, v in s["boxes_by_class"].items()),
                ("mean AQR (all frames, zeros included)", s["aqr_mean_all"]),
                ("mean AQR (frames with a positive)", s["aqr_mean_positive"]),
            ]
        )
    ]
    if s["frames"]:
        fig = _figure(7.0, 3.4)
        ax = fig.add_subplot()
        edges = np.array(s["aqr_bin_edges"])
        ax.bar(
            edges[:-1],
            s["aqr_hist"],
            width=np.diff(edges),
            align="edge",
            color="#7a9e3d",
            edgecolor="white",
        )
        ax.set_xlabel("frame AQR (best positive box, Eq. 4)")
        ax.set_ylabel("frames")
        ax.set_title(f"{s['no_positive']} frames with no positive (AQR 0) not shown", fontsize=9)
        parts.append(_png_tag(fig, "AQR histogram of the frames with a diseased or dead plant."))
    records = pick_frames(run.records, 12, "positives")
    if records:

        sheet = contact_sheet(run.dataset, records, cols=4)
        ok, png = cv2.imencode(".png", sheet)
        if ok:
            parts.append(
                _png_tag(
                    png.tobytes(),
                    "Sample frames, low to high AQR: green healthy, orange diseased, magenta dead.",
                )
            )
    else:
        parts.append(_missing("the dataset holds no images (image-less run): no sample frames"))
    return "".join(parts)


def _section_qtable(run: _Run) -> str:
    q = run.qtable
    if (run.root / "plots" / "qtable_heatmap.png").exists():
        return ""  # the trainer's own heatmap is on the page under "Training plots"
    if q is None:
        return _missing("no qtable.json in the run: no Q-table heatmap") if run.is_training else ""
    # lazy: training.plots loads matplotlib; only a training run's report draws the heatmap
    from aqr_field.training.plots import qtable_heatmap_png

    g = run.grid
    png = qtable_heatmap_png(q, *((g.width_m, g.length_m) if g is not None else ()))
    return _png_tag(
        png,
        "Scout Q-table: max over actions per cell, greedy actions, and the top-5 capture region.",
    )


def _section_episodes(run: _Run) -> str:
    e = run.episodes
    if (run.root / "plots" / "learning_curves.png").exists():
        return ""  # the trainer's own curves are on the page under "Training plots"
    if e is None:
        return _missing("no episodes.csv in the run") if run.is_training else ""
    numeric = {k: v for k, v in e.items() if isinstance(v, np.ndarray) and np.isfinite(v).any()}
    x_key = next((k for k in ("episode", "ep") if k in numeric), None)
    x = numeric.pop(x_key) if x_key else np.arange(len(next(iter(e.values()))))
    if not numeric:
        return _missing("episodes.csv has no numeric columns")
    key = [k for k in _KEY_EPISODE_COLUMNS if k in numeric]
    numeric = {k: numeric[k] for k in key} if key else dict(list(numeric.items())[:8])
    fig = _figure(7.5, 1.6 + 1.5 * len(numeric))
    axes = fig.subplots(len(numeric), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (name, values) in zip(axes, numeric.items(), strict=True):
        ax.plot(x, values, lw=0.8, color="tab:green")
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(x_key or "row")
    return _png_tag(fig, "Training curves from episodes.csv.")


def _section_plots(run: _Run) -> str:
    folder = run.root / "plots"
    if not folder.is_dir():
        return ""
    return "".join(_png_tag(p.read_bytes(), p.name) for p in sorted(folder.glob("*.png")))


# -- page --------------------------------------------------------------------------------


def build_report(run_dir: str | Path, mission=None) -> str:
    """The HTML text of the report for ``run_dir`` (``mission``: see ``write_report``)."""
    root = Path(run_dir)
    if not root.is_dir():
        raise AqrError(f"{root}: no such run folder")
    run = _Run(root, mission)
    if not (run.is_mission or run.is_training or run.dataset or run.qtable):
        raise AqrError(
            f"{root}: not a run folder (no journal.jsonl, telemetry.csv, episodes.csv, "
            "metrics.json, qtable.json or dataset/)"
        )
    kind = " and ".join(
        k for k, on in (("mission", run.is_mission), ("training", run.is_training)) if on
    )
    sections = [
        ("Sick plants", _section_lead(run)),
        ("Summary", _section_summary(run)),
        ("Detection map", _section_detection_map(run)),
        ("Field and flight paths", _section_field(run)),
        ("Detections over the scout route", _section_detection_curve(run)),
        ("Position estimate", _section_kf(run)),
        ("Dataset", _section_dataset(run)),
        ("Scout Q-table", _section_qtable(run)),
        ("Training", _section_episodes(run)),
        ("Training plots", _section_plots(run)),
    ]
    expected = (
        ["summary.json", "journal.jsonl", "telemetry.csv", "dataset/"] if run.is_mission else []
    )
    expected += ["episodes.csv", "qtable.json", "metrics.json"] if run.is_training else []
    absent = [name for name in expected if not (root / name.rstrip("/")).exists()]
    notes = run.missing + ([f"not in the run folder: {', '.join(absent)}"] if absent else [])
    body = "".join(
        f"<h2>{html.escape(title)}</h2>{content}" for title, content in sections if content
    )
    title = f"aqr-field report: {root.resolve().name}"
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
        f'<h1>{html.escape(title)}</h1><p class="sub">{html.escape(kind or "run")} run · '
        f"{html.escape(str(root.resolve()))}</p>"
        + "".join(_missing(n) for n in notes)
        + body
        + "</body></html>\n"
    )


def write_report(run_dir: str | Path, out_path: str | Path | None = None, mission=None) -> Path:
    """Write the report (default ``RUN_DIR/report.html``) atomically; return its path.

    ``mission`` (a ``Mission`` or the path of its YAML) gives the field grid; without it
    the report looks for ``mission.yaml`` in the run folder, then for a YAML path in
    ``summary.json`` (``mission_file``).
    """
    text = build_report(run_dir, mission)
    out = Path(out_path) if out_path is not None else Path(run_dir) / REPORT_NAME
    if not out.parent.is_dir():
        raise AqrError(f"--out {out}: folder {out.parent} does not exist")
    write_atomic(out, text.encode("utf-8"))
    return out
