"""``aqr-fly fly`` / ``rehearse``: runs, run folders, overrides, refusals, Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest
from exec_support import AQR_FLY, write_small_mission

from aqr_field.cli import main
from aqr_field.dataset.layout import read_index
from aqr_field.flight.journal import read_journal

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def mission(tmp_path):
    return write_small_mission(tmp_path / "m", scout_steps=10, capture_steps=2)


def test_fly_shorthand_flies_and_leaves_a_run_folder(mission, tmp_path, capsys):
    out = tmp_path / "run"
    assert main([str(mission), "--out", str(out), "--no-images"]) == 0
    text = capsys.readouterr().out
    assert (out / "report.html").is_file()
    assert "detection rate" in text and "simulated / wall time" in text
    assert "[" in text  # stdout is not a terminal: plain progress lines
    for name in ("journal.jsonl", "telemetry.csv", "summary.json", "mission.yaml", "dataset"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    # 2 capture steps: a frame, then a move (never a second frame of the same subcell)
    assert summary["backend"] == "sim" and summary["capture_actions"] == 1
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())
    assert read_journal(out / "journal.jsonl")[-1]["ev"] == "run_end"


def test_image_size_sets_the_rendered_pixels_not_the_labels(mission, tmp_path):
    runs = {}
    for size in ("320x180", "480x270"):
        out = tmp_path / size
        assert (
            main(["rehearse", str(mission), "--out", str(out), "--image-size", size, "--no-report"])
            == 0
        )
        runs[size] = read_index(out / "dataset")
    w, h = 320, 180
    assert runs["320x180"] and all((r["width"], r["height"]) == (w, h) for r in runs["320x180"])
    assert all((r["width"], r["height"]) == (480, 270) for r in runs["480x270"])
    for a, b in zip(runs["320x180"], runs["480x270"], strict=True):  # same flight, same labels
        assert a["frame_id"] == b["frame_id"]
        assert np.allclose([x[1:5] for x in a["boxes"]], [x[1:5] for x in b["boxes"]], atol=1e-6)
        image = cv2.imread(str(tmp_path / "320x180" / "dataset" / a["image"]))
        assert image.shape == (h, w, 3)


def test_each_run_gets_a_fresh_folder_under_the_missions_output(mission, capsys):
    flags = ["--no-images", "--no-report"]
    started = datetime.now(timezone.utc).replace(microsecond=0)
    for cmd in ("rehearse", "rehearse", "fly"):  # the same mission again is a new run
        assert main([cmd, str(mission), *flags]) == 0
    runs = sorted((mission.parent / "runs" / "small").iterdir())
    assert len(runs) == 3 and all((r / "summary.json").is_file() for r in runs)
    printed = {
        line.split(": ", 1)[1]
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("run folder: ")
    }
    assert printed == {str(r) for r in runs}
    rehearsals = [r.name for r in runs if r.name.endswith("-rehearsal")]
    assert len(rehearsals) == 2
    now = datetime.now(timezone.utc)
    for r in runs:  # UTC stamps of while the runs ran (however long load made that)
        stamp = datetime.strptime(r.name[:15], "%Y%m%d-%H%M%S").replace(tzinfo=timezone.utc)
        assert started <= stamp <= now
    # a run folder from the default place resumes like any other (a finished one refuses)
    assert main(["fly", str(mission), "--resume", str(runs[0]), *flags]) == 2


def test_rehearse_overrides_wind_gps_and_seed(mission, tmp_path):
    out = tmp_path / "run"
    args = [
        "rehearse",
        str(mission),
        "--out",
        str(out),
        "--no-images",
        "--wind",
        "6",
        "--gps-sigma",
        "2.5",
        "--seed",
        "11",
        "--route",
        "value-coverage",
    ]
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["sim"]["wind_m_s"] == 6.0 and s["sim"]["gps_sigma_m"] == 2.5
    assert s["sim"]["seed"] == 11 and s["route"] == "value-coverage"


def test_existing_run_folder_is_never_overwritten(mission, tmp_path, capsys):
    out = tmp_path / "run"
    assert main([str(mission), "--out", str(out), "--no-images", "--no-report"]) == 0
    before = (out / "journal.jsonl").read_bytes()
    capsys.readouterr()
    assert main([str(mission), "--out", str(out), "--no-images"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists" in err[0] and "--resume" in err[0]
    assert (out / "journal.jsonl").read_bytes() == before
    # --resume of a finished run refuses too; --force replaces it
    assert main([str(mission), "--resume", str(out), "--no-images"]) == 2
    assert main([str(mission), "--out", str(out), "--force", "--no-images", "--no-report"]) == 0
    assert (out / "journal.jsonl").read_bytes() != before


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["rehearse", "--wind", "-3"], "--wind"),
        (["rehearse", "--gps-sigma", "99"], "--gps-sigma"),
        (["rehearse", "--wind", "20"], "sim.wind.mean_m_s: 20 m/s mean + 2 x 1 m/s gusts"),
        (["rehearse", "--wind", "25"], "at or above the vehicle's maximum airspeed (19.6 m/s)"),
        (["rehearse", "--fault", "meteor@10"], "--fault"),
        (["rehearse", "--fault", "gps-jump@10:nobody"], "nobody"),
        (["rehearse", "--fault", "reject:selfdestruct"], "command"),
        (["rehearse", "--backend", "sitl", "--fault", "gust@5"], "--fault"),
        (["rehearse", "--backend", "mavlink-sim", "--fault", "reject:capture"], "reject:capture"),
        (["rehearse", "--speed", "3"], "--speed: only --backend mavlink-sim"),
        (["rehearse", "--backend", "mavlink-sim", "--speed", "0"], "--speed: 0 is outside"),
        (["rehearse", "--backend", "mavlink-sim", "--speed", "50"], "--speed: 50 is outside"),
        (["fly", "--resume", "NOWHERE"], "--resume"),
        (["rehearse", "--image-size", "abc"], "--image-size: expected WIDTHxHEIGHT like 1920x1080"),
        (["fly", "--image-size", "1920x0"], "--image-size"),
        (["fly", "--image-size", "100000x100"], "--image-size"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(mission, tmp_path, capsys, extra, needle):
    cmd, *flags = extra
    flags = [f if f != "NOWHERE" else str(tmp_path / "nowhere") for f in flags]
    out = tmp_path / "run"
    assert main([cmd, str(mission), "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]
    assert not out.exists()  # nothing written (and nothing was built or armed)


def test_an_output_that_is_a_file_is_one_line_and_exit_2(mission, capsys):
    (mission.parent / "runs").mkdir()
    (mission.parent / "runs" / "small").write_text("not a folder")
    assert main(["rehearse", str(mission), "--no-images"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].count("output: cannot make a run folder under") == 1


def test_bad_mission_and_missing_policy(tmp_path, capsys, mission):
    assert main([str(tmp_path / "absent.yaml")]) == 2
    assert "no such mission file" in capsys.readouterr().err
    text = mission.read_text().replace("policy: policy.aqrpkg", "policy: gone.aqrpkg")
    broken = mission.with_name("broken.yaml")
    broken.write_text(text)
    assert main([str(broken), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "gone.aqrpkg" in err[0]
    assert not (tmp_path / "run").exists()


def test_force_refuses_to_delete_a_folder_that_is_not_a_run(mission, tmp_path, capsys):
    precious = tmp_path / "thesis"
    precious.mkdir()
    (precious / "chapter1.tex").write_text("...")
    assert main([str(mission), "--out", str(precious), "--force"]) == 2
    assert (precious / "chapter1.tex").is_file()


def test_ctrl_c_returns_and_lands_every_vehicle(tmp_path):
    path = write_small_mission(tmp_path / "m", scout_steps=60, capture_steps=40)
    out = tmp_path / "run"
    cmd = [
        *AQR_FLY,
        "rehearse",
        str(path),
        "--out",
        str(out),
        "--no-images",
        "--plain",
    ]
    child = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    journal = out / "journal.jsonl"
    deadline = time.monotonic() + 120.0
    while True:  # poll the journal until both drones are up and the scout is working
        events = read_journal(journal) if journal.exists() else []
        if sum(e["ev"] == "scout_step" for e in events) >= 3:
            break
        assert child.poll() is None, child.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline
        time.sleep(0.005)
    child.send_signal(signal.SIGINT)
    assert child.wait(120) == 130
    events = read_journal(journal)
    interrupts = {
        e["vehicle"] for e in events if e["ev"] == "failsafe" and e["failsafe"] == "interrupt"
    }
    assert interrupts == {"scout", "capture"}
    landed = {e["vehicle"] for e in events if e["ev"] == "landed"}
    assert landed == {"scout", "capture"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"]
    assert all(v["landed"] and v["inside_fence"] for v in summary["vehicles"].values())


def test_resume_needs_the_same_sim_settings(mission, tmp_path, capsys):
    out = tmp_path / "run"
    flags = ["--no-images", "--no-report"]
    assert main(["rehearse", str(mission), "--out", str(out), "--seed", "4", *flags]) == 0
    capsys.readouterr()
    assert main(["rehearse", str(mission), "--resume", str(out), "--seed", "5", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seed" in err[0]


@pytest.mark.parametrize("edit,needle", [
    (("policy: policy.aqrpkg", "policy: gone.aqrpkg"), "gone.aqrpkg does not exist"),
    (("policy: policy.aqrpkg\n", ""), "policy: a mission needs a policy package to fly"),
    # a fence 0.5 m outside the field: the scout route fits, orbits of edge plants do not
    (("geofence: {margin_m: 15", "geofence: {margin_m: 0.5"), "orbits (1.2 m around plants"),
])
def test_check_and_fly_refuse_the_same_missions(mission, tmp_path, capsys, edit, needle):
    broken = mission.with_name("broken.yaml")
    broken.write_text(mission.read_text().replace(*edit))
    assert main(["check", str(broken)]) == 2
    check_err = capsys.readouterr().err.strip().splitlines()
    assert main(["fly", str(broken), "--out", str(tmp_path / "run")]) == 2
    fly_err = capsys.readouterr().err.strip().splitlines()
    assert len(check_err) == 1 and needle in check_err[0]
    assert fly_err == check_err
    assert not (tmp_path / "run").exists()
    # and the unedited mission passes both
    assert main(["check", str(mission)]) == 0


@pytest.mark.parametrize("out_given", [True, False])
def test_a_flight_that_hears_no_autopilot_leaves_no_run_folder(tmp_path, monkeypatch, capsys,
                                                               out_given):
    # no PX4 on the port: the connection times out before anything is armed; the retry
    # with the same --out must not be refused for a folder holding no flight
    monkeypatch.setattr("aqr_field.flight.executor.CONNECT_TIMEOUT_S", 1.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    text = (REPO / "missions" / "px4_sitl.yaml").read_text()
    text = text.replace("udpin://0.0.0.0:14540", f"udpin://127.0.0.1:{port}")
    text = text.replace("../policies/demo.aqrpkg", str(REPO / "policies" / "demo.aqrpkg"))
    text = text.replace("output: ../runs/px4-sitl", f"output: {tmp_path / 'runs'}")
    mission = tmp_path / "px4.yaml"
    mission.write_text(text)
    out = tmp_path / "run"
    argv = ["fly", str(mission), "--plain", "--yes"] + (["--out", str(out)] if out_given else [])
    assert main(argv) == 2
    assert "no autopilot heard" in capsys.readouterr().err
    assert not out.exists()
    assert not any((tmp_path / "runs").glob("*"))
