"""Datasets: written from rendered frames, checked, resumed after a crash, curated, previewed."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from aqr_field.cli import main
from aqr_field.dataset.check import check_dataset
from aqr_field.dataset.curate import select_train
from aqr_field.dataset.layout import read_index, split_of
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.errors import DatasetError
from aqr_field.field.aqr import aqr_score, frame_aqr
from aqr_field.field.camera import CLASS_NAMES, Box, Camera, camera_extrinsics, project_plants
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import generate_plantation
from sim_backend.renderer import render

CAMERA = Camera(320, 180)


def rendered_dataset(root: Path, n_frames: int = 12, seed: int = 3) -> DatasetWriter:
    """Frames over a small plantation: nadir capture frames and oblique orbit frames."""
    plants = generate_plantation(seed, rows=4, plants_per_row=8)
    rng = np.random.default_rng(seed)
    K = CAMERA.intrinsics()
    writer = DatasetWriter(root, seed=0, val_frac=0.3)
    for k in range(n_frames):
        i = int(rng.integers(len(plants.x_m)))
        x, y = float(plants.x_m[i]), float(plants.y_m[i])
        if k % 3 == 2:  # orbit: 1.2 m from the plant, looking at it
            az = np.radians(60.0 * k)
            pose = CameraPoseStamp(
                x + 1.2 * np.sin(az), y + 1.2 * np.cos(az), 2.0, (np.degrees(az) + 180) % 360, -20.0
            )
            source = "orbit"
        else:
            pose = CameraPoseStamp(
                x + rng.normal(0, 0.5),
                y + rng.normal(0, 0.5),
                4.0,
                float(rng.uniform(0, 360)),
                -90.0,
            )
            source = "capture"
        R, t = camera_extrinsics(pose)
        image = render(K, R, t, CAMERA.width_px, CAMERA.height_px, plants, rng)
        boxes = project_plants(CAMERA, pose, plants)
        writer.write_frame(
            image,
            boxes,
            source=source,
            pose=pose,
            lat=-21.23,
            lon=-47.81,
            alt_rel=pose.up_m,
            time_s=float(k),
            aqr=frame_aqr(boxes),
            mission="test",
        )
    return writer


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ds") / "dataset"
    rendered_dataset(root).close()
    return root


def test_rendered_dataset_passes_check(dataset, capsys):
    assert main(["dataset", "check", str(dataset)]) == 0
    assert "ok:" in capsys.readouterr().out
    problems, summary = check_dataset(dataset)
    assert problems == []
    assert summary["frames"] == 12 and summary["images"]["train"] + summary["images"]["val"] == 12


def test_layout_follows_ultralytics_format(dataset):
    """ultralytics cannot import here (it needs torchvision, which does not import beside
    this torch), so check its documented detection format the way its loader reads it
    (ultralytics.data.utils: check_det_dataset, img2label_paths, verify_image_label)."""
    doc = yaml.safe_load((dataset / "data.yaml").read_text())
    assert "path" not in doc  # Ultralytics roots it at data.yaml's folder: it may move
    assert doc["train"] == "images/train" and doc["val"] == "images/val"
    assert doc["names"] == {0: "healthy", 1: "diseased", 2: "dead"} and doc["nc"] == 3
    n_images = 0
    for split in ("train", "val"):
        for image in (dataset / doc[split]).iterdir():
            n_images += 1
            assert image.suffix == ".jpg"
            # img2label_paths: last /images/ -> /labels/, extension -> .txt
            label = Path(
                f"{os.sep}labels{os.sep}".join(str(image).rsplit(f"{os.sep}images{os.sep}", 1))
            )
            label = label.with_suffix(".txt")
            assert label.is_file()
            im = cv2.imread(str(image))
            assert im.shape == (180, 320, 3)
            assert image.read_bytes()[-2:] == b"\xff\xd9"  # complete JPEG
            rows = [line.split() for line in label.read_text().splitlines() if line.strip()]
            lb = np.array(rows, dtype=np.float32).reshape(-1, 5)
            assert (lb[:, 0] % 1 == 0).all() and (lb[:, 0] < doc["nc"]).all()
            assert lb.min(initial=0) >= 0 and lb[:, 1:].max(initial=0) <= 1.0
            assert len(np.unique(lb, axis=0)) == len(lb)
    assert n_images == 12


def test_labels_are_the_camera_boxes_and_index_records_them(dataset):
    records = read_index(dataset)
    assert {r["source"] for r in records} == {"capture", "orbit"}
    for r in records:
        assert r["split"] == split_of(r["frame_id"], 0, 0.3)
        lines = (dataset / r["label"]).read_text().splitlines()
        assert len(lines) == len(r["boxes"]) == sum(r["class_counts"].values())
        for line, (cls, cx, cy, w, h, _) in zip(lines, r["boxes"], strict=True):
            assert line == Box(cls, cx, cy, w, h, 0, cls > 0).yolo_line()
        positives = [b for b in r["boxes"] if b[0] > 0]
        best = max((aqr_score(*b[1:5]) for b in positives), default=0.0)
        assert r["aqr"] == pytest.approx(best)
        assert r["pose"]["pitch_deg"] in (-90.0, -20.0) and r["projected"] is False


def write_box_frames(root: Path, aqrs_sizes, seed=0, val_frac=0.2, image=True):
    """Frames holding one diseased box each, centred, of the given side (normalised)."""
    img = np.full((36, 64, 3), 90, np.uint8) if image else None
    with DatasetWriter(root, seed=seed, val_frac=val_frac) as w:
        for k, side in enumerate(aqrs_sizes):
            boxes = [Box(1, 0.5, 0.5, side, side, k, True)] if side else []
            w.write_frame(
                img,
                boxes,
                source="capture",
                pose=None,
                lat=0.0,
                lon=0.0,
                alt_rel=4.0,
                time_s=float(k),
                aqr=None,
                mission="m",
                frame_id=f"f{k:03d}",
            )


def test_crash_window_files_are_discarded_and_torn_line_dropped(tmp_path):
    root = tmp_path / "ds"
    write_box_frames(root, [0.1, 0.2, 0.15])
    split = read_index(root)[0]["split"]
    # a crash after the label and image of f003 but before its index line...
    (root / f"labels/{split}/f003.txt").write_text("1 0.5 0.5 0.1 0.1\n")
    (root / f"images/{split}/f003.jpg").write_bytes(b"half")
    (root / f"labels/{split}/.f004.txt.123.part").write_text("1 0.5")
    with open(root / "index.jsonl", "a") as f:  # ... or in the middle of the index line
        f.write('{"v":1,"frame_id":"f005","spl')
    problems, _ = check_dataset(root)
    assert any("f003" in p and "not in index.jsonl" in p for p in problems)
    assert any("temp file" in p for p in problems)
    assert any("incomplete" in p for p in problems)
    assert main(["dataset", "check", str(root)]) == 2

    w = DatasetWriter(root, seed=0, val_frac=0.2)
    assert w.frame_ids() == {"f000", "f001", "f002"}
    assert w.discarded == ["f003"]
    # the frame is written again on resume, whole
    w.write_frame(
        np.zeros((36, 64, 3), np.uint8),
        [Box(2, 0.5, 0.5, 0.1, 0.1, 9, True)],
        source="orbit",
        pose=None,
        lat=0,
        lon=0,
        alt_rel=2,
        time_s=9,
        aqr=None,
        mission="m",
        frame_id="f003",
    )
    w.close()
    assert check_dataset(root)[0] == []
    assert [r["frame_id"] for r in read_index(root)] == ["f000", "f001", "f002", "f003"]


def test_resume_with_another_seed_is_refused_and_duplicates_rejected(tmp_path):
    root = tmp_path / "ds"
    write_box_frames(root, [0.1] * 20)
    with pytest.raises(DatasetError, match="seed"):
        DatasetWriter(root, seed=1, val_frac=0.2)
    bare = dict(pose=None, lat=0, lon=0, alt_rel=15, time_s=0, aqr=0, mission="m")
    with DatasetWriter(root, seed=0, val_frac=0.2) as w:
        with pytest.raises(DatasetError, match="already"):
            w.write_frame(None, [], source="scout", frame_id="f000", **bare)
        with pytest.raises(DatasetError, match="source"):
            w.write_frame(None, [], source="drone", **bare)
        with pytest.raises(DatasetError, match="frame_id"):
            w.write_frame(None, [], source="scout", frame_id="../escape", **bare)
        with pytest.raises(DatasetError, match="image"):
            w.write_frame(np.zeros((4, 4, 3), np.float32), [], source="scout", **bare)


def test_split_is_stable_and_near_val_frac():
    ids = [f"capture-{k:06d}" for k in range(4000)]
    val = sum(split_of(i, 0, 0.2) == "val" for i in ids) / len(ids)
    assert 0.18 < val < 0.22
    assert [split_of(i, 0, 0.2) for i in ids[:50]] == [split_of(i, 0, 0.2) for i in ids[:50]]
    assert [split_of(i, 0, 0.2) for i in ids] != [split_of(i, 1, 0.2) for i in ids]


def test_image_less_frames_are_index_only(tmp_path):
    root = tmp_path / "ds"
    write_box_frames(root, [0.1, 0.2], image=False)
    records = read_index(root)
    assert all(r["image"] is None and r["label"] is None for r in records)
    assert all(r["boxes"] for r in records)
    assert not any((root / "images").rglob("*.*")) and not any((root / "labels").rglob("*.*"))


@pytest.mark.parametrize(
    "tamper, expect",
    [
        (lambda lbl, img: lbl.write_text("3 0.5 0.5 0.1 0.1\n"), "class 3"),
        (lambda lbl, img: lbl.write_text("1 0.5 0.5 0.1\n"), "expected 5 fields"),
        (lambda lbl, img: lbl.write_text("1 0.95 0.5 0.2 0.1\n"), "outside the image"),
        (lambda lbl, img: lbl.write_text("1 0.5 0.5 0 0.1\n"), "zero size"),
        (lambda lbl, img: lbl.write_text("1 0.5 1.5 0.1 0.1\n"), "outside [0, 1]"),
        (lambda lbl, img: lbl.unlink(), "no label file"),
        (lambda lbl, img: img.unlink(), "does not exist"),
        (lambda lbl, img: img.write_bytes(img.read_bytes()[:-50]), "truncated"),
    ],
)
def test_check_names_each_problem(tmp_path, tamper, expect, capsys):
    root = tmp_path / "ds"
    write_box_frames(root, [0.1] * 8, val_frac=0.5)
    r = read_index(root)[0]
    tamper(root / r["label"], root / r["image"])
    problems, _ = check_dataset(root)
    assert any(expect in p for p in problems), problems
    assert main(["dataset", "check", str(root)]) == 2
    assert expect in capsys.readouterr().err


def test_check_refuses_a_moved_data_yaml_and_missing_folder(tmp_path, capsys):
    root = tmp_path / "ds"
    write_box_frames(root, [0.1] * 8, val_frac=0.5)
    moved = tmp_path / "moved"
    root.rename(moved)
    assert check_dataset(moved)[0] == []  # data.yaml names no root: the folder may move
    # an older writer's data.yaml with its absolute root: right only where it was written
    doc = yaml.safe_load((moved / "data.yaml").read_text())
    (moved / "data.yaml").write_text(yaml.safe_dump({"path": str(root.resolve()), **doc}))
    assert any("not this folder" in p for p in check_dataset(moved)[0])
    DatasetWriter(moved, seed=0, val_frac=0.5).close()  # reopening rewrites it without
    assert check_dataset(moved)[0] == []
    assert main(["dataset", "check", str(tmp_path / "nope")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_curate_cuts_aqr_quartiles(tmp_path, capsys):
    root = tmp_path / "ds"
    sides = np.random.default_rng(5).uniform(0.02, 0.3, 60)
    sides[::10] = 0.0  # frames with no positive: never in a curated training set
    write_box_frames(root, sides, val_frac=0.25)
    records = read_index(root)
    pool = sorted(
        (r for r in records if r["split"] == "train" and r["aqr"] > 0),
        key=lambda r: (r["aqr"], r["frame_id"]),
    )
    val_ids = {r["frame_id"] for r in records if r["split"] == "val"}
    quarters = [select_train(records, f"q{q}") for q in (1, 2, 3, 4)]
    assert [len(q) for q in quarters] == [
        round((k + 1) * len(pool) / 4) - round(k * len(pool) / 4) for k in range(4)
    ]
    for lo, hi in zip(quarters[:-1], quarters[1:], strict=True):
        assert max(r["aqr"] for r in lo) <= min(r["aqr"] for r in hi)
    assert sum(quarters, []) == pool
    cut = np.quantile([r["aqr"] for r in pool], 0.75)  # independent: numpy's quartile
    assert min(r["aqr"] for r in quarters[3]) == pytest.approx(cut, abs=0.05)

    out = tmp_path / "q4"
    assert main(["dataset", "curate", str(root), "--split", "q4", "--out", str(out)]) == 0
    curated = read_index(out)
    assert [r["frame_id"] for r in curated if r["split"] == "train"] == [
        r["frame_id"] for r in quarters[3]
    ]
    assert {r["frame_id"] for r in curated if r["split"] == "val"} == val_ids
    assert check_dataset(out)[0] == []
    summary = json.loads((out / "curation.json").read_text())
    assert summary["aqr_mean"] == pytest.approx(np.mean([r["aqr"] for r in quarters[3]]))

    rand = select_train(records, "random", seed=4)
    assert len(rand) == len(quarters[3]) and rand == select_train(records, "random", seed=4)
    assert {r["frame_id"] for r in rand} <= {r["frame_id"] for r in pool}
    assert select_train(records, "full") == pool

    capsys.readouterr()
    assert main(["dataset", "curate", str(root), "--split", "q4", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (
        main(["dataset", "curate", str(root), "--split", "q5", "--out", str(tmp_path / "x")]) == 2
    )
    assert not (tmp_path / "x").exists()


def test_stats_counts_classes_sources_and_aqr(dataset, capsys):
    assert main(["dataset", "stats", str(dataset), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    records = read_index(dataset)
    assert s["frames"] == 12
    assert s["frames_by_source"] == {"scout": 0, "capture": 8, "orbit": 4, "import": 0}
    for cls, name in enumerate(CLASS_NAMES):
        assert s["boxes_by_class"][name] == sum(b[0] == cls for r in records for b in r["boxes"])
    assert sum(s["aqr_hist"]) + s["no_positive"] == 12
    assert main(["dataset", "stats", str(dataset)]) == 0
    assert "AQR histogram" in capsys.readouterr().out


def test_preview_draws_a_sheet_with_boxes(dataset, tmp_path):
    out = tmp_path / "sheet.png"
    assert (
        main(["dataset", "preview", str(dataset), "--out", str(out), "-n", "8", "--cols", "4"]) == 0
    )
    sheet = cv2.imread(str(out))
    assert sheet.shape == (2 * (180 + 22), 4 * 320, 3)
    # box outlines in the class colours are on the sheet
    colours = {(80, 200, 60), (0, 165, 255), (220, 60, 220)}
    px = {tuple(int(v) for v in p) for p in sheet.reshape(-1, 3)[::7]}
    assert colours & px


WRITER_LOOP = """
import sys
import numpy as np
from aqr_field.field.camera import Box
from aqr_field.dataset.writer import DatasetWriter

w = DatasetWriter(sys.argv[1], seed=0, val_frac=0.3)
img = np.random.default_rng(0).integers(0, 255, (540, 960, 3), dtype=np.uint8)
k = len(w)
while True:
    w.write_frame(img, [Box(1, 0.5, 0.5, 0.2, 0.2, k, True)], source="capture", pose=None,
                  lat=0.0, lon=0.0, alt_rel=4.0, time_s=float(k), aqr=None, mission="kill")
    k += 1
"""


def test_sigkill_mid_write_loses_nothing_committed(tmp_path):
    """A writer killed with SIGKILL at an arbitrary moment: on reopen every indexed frame is
    whole (image decodes, label matches) and the folder passes check."""
    import signal
    import subprocess
    import sys
    import time

    root = tmp_path / "ds"
    for run in range(2):  # kill, resume, kill again
        proc = subprocess.Popen([sys.executable, "-c", WRITER_LOOP, str(root)])
        deadline = time.monotonic() + 60
        target = 8 * (run + 1)
        while time.monotonic() < deadline:
            index = root / "index.jsonl"
            if index.exists() and index.read_bytes().count(b"\n") >= target:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        DatasetWriter(root, seed=0, val_frac=0.3).close()  # reopen: discard the uncommitted
        problems, summary = check_dataset(root)
        assert problems == []
        assert summary["frames"] >= target
        for r in read_index(root):
            assert cv2.imread(str(root / r["image"])) is not None
            assert (root / r["label"]).read_text() == "1 0.500000 0.500000 0.200000 0.200000\n"


def test_curate_refuses_index_paths_that_leave_the_dataset(tmp_path, capsys):
    """An index line naming ``../`` paths once made curate read, and write, outside both
    folders; every index path must now resolve inside its dataset, or nothing is written."""
    root = tmp_path / "work" / "ds"
    rendered_dataset(root, n_frames=6).close()
    lines = [json.loads(x) for x in (root / "index.jsonl").read_text().splitlines()]
    train = next(r for r in lines if r["split"] == "train" and r["aqr"] > 0)
    secret = tmp_path / "secret.jpg"  # a real file outside the dataset, where ../ leads
    secret.write_bytes((root / train["image"]).read_bytes())
    train["image"] = "images/train/../../../secret.jpg"
    train["label"] = "labels/train/../../../../planted.txt"
    (root / "index.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    out = tmp_path / "work" / "curated"
    assert main(["dataset", "curate", str(root), "--split", "full", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a path images/{train,val}/NAME inside the dataset" in err[0]
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before  # nothing new anywhere
    assert main(["dataset", "check", str(root)]) == 2
    assert "images/train/../../../secret.jpg" in capsys.readouterr().err
