"""The run report: one self-contained HTML page that shows the plots, even from a partial run."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from aqr_field.cli import main
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.field.aqr import frame_aqr
from aqr_field.field.camera import Camera, camera_extrinsics, project_plants
from aqr_field.flight.journal import Journal, TelemetryCsv
from aqr_field.policy.qtable import ScoutQTable
from aqr_field.report import build_report, write_report
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import generate_plantation
from sim_backend.renderer import render

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


class _Refs(HTMLParser):
    """Every URL-bearing attribute of the page."""

    def __init__(self):
        super().__init__()
        self.refs: list[tuple[str, str, str]] = []
        self.tags: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for key, value in attrs:
            if key in ("src", "href", "srcset", "action", "data", "poster"):
                self.refs.append((tag, key, value or ""))


def mission_run(root: Path, with_truth: bool = True) -> Path:
    """A rehearsal-like run folder written by the real journal, telemetry and dataset writers."""
    root.mkdir()
    shutil.copy(REPO / "missions" / "demo.yaml", root / "mission.yaml")
    plants = generate_plantation(0, rows=29, plants_per_row=51, width_m=104.3, length_m=77.5)
    rng = np.random.default_rng(0)
    journal = Journal(root / "journal.jsonl")
    tele = TelemetryCsv(root / "telemetry.csv")
    for k in range(40):
        t = float(k)
        for name, (e, n) in (
            ("scout", (5 + 2.4 * k, 8 + 1.2 * k)),
            ("capture", (30 + 0.5 * k, 40.0)),
        ):
            te, tn = e + rng.normal(0, 0.3), n + rng.normal(0, 0.3)
            tele.row(
                time_s=t,
                vehicle=name,
                mode="MISSION",
                armed=True,
                in_air=True,
                lat=-21.23,
                lon=-47.81,
                alt_rel_m=15.0,
                gps_e_m=te + rng.normal(0, 2.0),
                gps_n_m=tn + rng.normal(0, 2.0),
                filt_e_m=e,
                filt_n_m=n,
                filt_sigma_m=0.8,
                true_e_m=te if with_truth else float("nan"),
                true_n_m=tn if with_truth else float("nan"),
                cell="1,1",
                battery_frac=1 - k / 100,
                phase="scout",
            )
        journal.write(
            "scout_step",
            vehicle="scout",
            index=k,
            planned=[k % 10, k // 10],
            action=0,
            cell=[k % 10, k // 10],
            enu=[5 + 2.4 * k, 8 + 1.2 * k],
            time_s=t,
        )
        if k % 7 == 3:
            journal.write(
                "detection",
                vehicle="scout",
                plants=[k, k + 1],
                radius_m=8.0,
                cell=[k % 10, k // 10],
                enu=[5 + 2.4 * k, 8 + 1.2 * k],
                time_s=t + 0.5,
            )
    journal.write(
        "region",
        source="scout",
        time_s=40.0,
        region={
            "col_min": 2,
            "col_max": 4,
            "row_min": 3,
            "row_max": 5,
            "u0": 0.2,
            "v0": 0.3,
            "u1": 0.5,
            "v1": 0.6,
        },
    )
    cam = Camera(480, 270)
    K = cam.intrinsics()
    with DatasetWriter(root / "dataset", seed=0, val_frac=0.3) as writer:
        for k in range(10):
            i = int(np.flatnonzero(plants.positive)[k])
            x, y = float(plants.x_m[i]), float(plants.y_m[i])
            pose = CameraPoseStamp(x + rng.normal(0, 0.6), y + rng.normal(0, 0.6), 4.0, 0.0, -90.0)
            R, tv = camera_extrinsics(pose)
            boxes = project_plants(cam, pose, plants)
            writer.write_frame(
                render(K, R, tv, 480, 270, plants, rng),
                boxes,
                source="orbit" if k > 6 else "capture",
                pose=pose,
                lat=-21.23,
                lon=-47.81,
                alt_rel=4.0,
                time_s=50.0 + k,
                aqr=frame_aqr(boxes),
                mission="demo",
            )
        journal.write(
            "orbit_start", vehicle="capture", plant=i, centre=[x, y], waypoints=12, time_s=60.0
        )
    journal.close()
    tele.close()
    (root / "summary.json").write_text(
        json.dumps({"mission": "demo", "detected": 12, "frames": 10})
    )
    return root


def training_run(root: Path) -> Path:
    root.mkdir()
    rng = np.random.default_rng(1)
    ScoutQTable(rng.normal(size=(100, 5))).save(root / "qtable.json")
    lines = ["episode,reward,detection_rate,epsilon"]
    lines += [
        f"{k},{rng.normal(k / 10):.3f},{min(1, k / 50):.3f},{0.995**k:.4f}" for k in range(60)
    ]
    (root / "episodes.csv").write_text("\n".join(lines) + "\n")
    (root / "metrics.json").write_text(json.dumps({"episodes": 60, "detection_rate": 0.98}))
    return root


def self_contained(page: str) -> _Refs:
    parser = _Refs()
    parser.feed(page)
    for tag, key, value in parser.refs:
        assert value.startswith(("data:image/png;base64,", "data:image/jpeg;base64,")), (
            tag, key, value[:60])
    assert "<script" not in page and "@import" not in page and "url(" not in page
    return parser


def test_mission_report_is_self_contained_and_has_the_plots(tmp_path, capsys):
    run = mission_run(tmp_path / "run")
    assert main(["report", str(run)]) == 0
    page = (run / "report.html").read_text()
    parser = self_contained(page)
    images = [v for _, _, v in parser.refs]
    assert len(images) >= 5  # field, detection curve, KF error, AQR histogram, sample frames
    for data in images:
        png = base64.b64decode(data.split(",", 1)[1])
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 100 and img.std() > 5  # a real picture
    for heading in (
        "Field and flight paths",
        "Detections over the scout route",
        "Position estimate",
        "Dataset",
    ):
        assert heading in page
    # the KF table: filtered error is the 0.3 m truth offset, raw GPS about 2 m per axis
    rms = [float(x) for x in re.findall(r"<td>(\d+\.\d+)</td>", page.split("KF RMS")[1])[:2]]
    assert 0.25 < rms[0] < 0.6 and 2.0 < rms[1] < 3.5


def test_mission_passed_by_the_caller_draws_the_grid(tmp_path):
    from aqr_field.mission import load_mission

    run = mission_run(tmp_path / "run")
    mission = load_mission(run / "mission.yaml")
    (run / "mission.yaml").unlink()
    assert "the field grid is not drawn" in build_report(run)
    assert "the field grid is not drawn" not in build_report(run, mission)


def test_report_says_what_is_missing(tmp_path):
    run = mission_run(tmp_path / "run", with_truth=False)
    (run / "summary.json").unlink()
    shutil.rmtree(run / "dataset")
    page = build_report(run)
    self_contained(page)
    assert "summary.json is missing" in page
    assert "no ground-truth columns" in page
    assert "no dataset/ folder" in page
    assert "not in the run folder: summary.json, dataset/" in page


def test_training_report(tmp_path):
    run = training_run(tmp_path / "train")
    out = write_report(run, tmp_path / "t.html")
    page = out.read_text()
    self_contained(page)
    assert "Scout Q-table" in page and "Training curves" in page
    assert page.count("data:image/png;base64,") == 2


def test_training_report_embeds_the_trainers_own_plots_once(tmp_path):
    run = training_run(tmp_path / "train")
    (run / "plots").mkdir()
    for name in ("learning_curves.png", "qtable_heatmap.png"):
        ok, png = cv2.imencode(".png", np.full((60, 80, 3), 200, np.uint8))
        (run / "plots" / name).write_bytes(png.tobytes())
    page = build_report(run)
    assert page.count("data:image/png;base64,") == 2  # theirs, not drawn again
    assert "learning_curves.png" in page and "qtable_heatmap.png" in page


def test_report_of_a_real_training_run(tmp_path, capsys):
    out = tmp_path / "train"
    assert main(["train", "--episodes", "2", "--seed", "1", "--out", str(out), "--quiet"]) == 0
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    self_contained(page)
    assert "learning_curves.png" in page and "qtable_heatmap.png" in page
    assert "detection_rate" in page and 'class="missing"' not in page


def test_not_a_run_folder_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "not a run folder" in err and "\n" not in err
    assert not (tmp_path / "empty" / "report.html").exists()


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_report_renders_in_headless_chromium(tmp_path):
    run = mission_run(tmp_path / "run")
    page = write_report(run)
    shot = tmp_path / "shot.png"
    profile = tmp_path / "profile"
    subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={profile}",
            f"--screenshot={shot}",
            "--window-size=1200,2400",
            page.as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2400, 1200)
    # not blank: the plots put many colours on the page
    colours = np.unique((img[::4, ::4] // 16).reshape(-1, 3), axis=0)
    assert len(colours) > 50


# --- a camera scout's flight: the crew's map and list first, in plain words -----------------


@pytest.fixture(scope="module")
def camera_flight(tmp_path_factory):
    """A small flight whose scout maps with the camera detector, with rendered pixels."""
    from exec_support import fly, write_small_mission
    from test_planner_resume import _camera_model

    folder = tmp_path_factory.mktemp("camera-report")
    path = write_small_mission(folder, policy="planner", scout_steps=10, capacity_min=8.0,
                               detector="model", detector_model=_camera_model())
    summary, _, _ = fly(path, folder / "run", images=True)
    run = folder / "run"
    shutil.copy(path, run / "mission.yaml")  # as `aqr-fly rehearse` leaves it
    (run / "summary.json").write_text(json.dumps(summary))
    return run


def test_the_report_leads_with_the_crews_map_and_the_sick_plant_list(camera_flight, capsys):
    assert main(["report", str(camera_flight)]) == 0
    page = (camera_flight / "report.html").read_text()
    self_contained(page)
    headings = re.findall(r"<h2>([^<]+)</h2>", page)
    assert headings[:2] == ["Sick plants", "Summary"]
    lead = page.split("<h2>Sick plants</h2>")[1].split("<h2>")[0]
    assert "Sick plants by row and plant number" in lead
    assert main(["export", str(camera_flight), "--out", str(camera_flight / "p.csv")]) == 0
    ids = [line.split(",")[0] for line in (camera_flight / "p.csv").read_text().splitlines()[1:]]
    listed = re.findall(r"<td>(m\d{5})</td>", lead)
    assert listed == ids  # the same list as the export, in its order
    assert lead.count('src="data:image/jpeg') >= 1  # a visited plant's best photo


def test_the_summary_is_plain_words_with_percentages(camera_flight):
    page = build_report(camera_flight)
    summary = page.split("<h2>Summary</h2>")[1].split("<h2>")[0]
    text = re.sub(r"<[^>]+>", " ", summary)
    assert not re.findall(r"\b[a-z]+_[a-z_]+\b", text)  # no snake_case keys
    assert "battery used" in text and "%" in text


def test_the_detection_curve_counts_a_camera_scouts_mapped_plants(camera_flight):
    from aqr_field.flight.journal import read_journal
    from aqr_field.report import detection_curve

    events = read_journal(camera_flight / "journal.jsonl")
    mapped = sum(len(e["plants"]) for e in events if e["ev"] == "mapped")
    assert mapped > 0 and not any(e["ev"] == "detection" for e in events)
    index, found = detection_curve(events)
    assert found[-1] > 0 and found[-1] <= mapped  # a plant mapped after the last step is not
    assert np.all(np.diff(found) >= 0)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")
def test_the_first_screen_at_1400_px_shows_the_map_and_the_list(camera_flight, tmp_path):
    page = write_report(camera_flight, tmp_path / "report.html")
    shot = tmp_path / "first-screen.png"
    subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
         "--window-size=1400,1000", page.as_uri()],
        check=True, capture_output=True, timeout=120,
    )
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (1000, 1400)
    below_title = img[220:]
    left, right = below_title[:, :600], below_title[:, 700:]
    # the map (left): the plot's class colours (orange diseased); the list (right): table
    # rule lines, many rows of them
    orange = (np.abs(left.astype(int) - (56, 145, 230)).sum(axis=2) < 60).sum()
    assert orange > 30
    grey_rows = ((np.abs(right.astype(int) - (220, 217, 213)).sum(axis=2) < 25).mean(axis=1)
                 > 0.5).sum()
    assert grey_rows >= 3
