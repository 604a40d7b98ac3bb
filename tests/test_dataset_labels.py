"""`aqr-fly dataset import|export`: labelling tools' files in, the AQR queue out and back.

Every import format is written here by hand for one 200 x 100 photo with three boxes,
whose YOLO lines are worked out below; the tiles and the sliced detection use windows
computed by hand from SAHI's rule.
"""

from __future__ import annotations

import json
import tracemalloc
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from pycocotools.coco import COCO
from test_detector import constant_model, ultralytics_output

from aqr_field.bounded_read import read_bounded
from aqr_field.cli import main
from aqr_field.dataset.check import check_dataset
from aqr_field.dataset.layout import read_index
from aqr_field.dataset.tiling import tile_boxes
from aqr_field.dataset.writer import DatasetWriter
from aqr_field.field.camera import Box
from aqr_field.perception.detections import Detections
from aqr_field.perception.detector import nms
from aqr_field.perception.slicing import detect_sliced, greedy_nmm, slice_windows

# the photo: 200 x 100 px; boxes x0, y0, x1, y1 and the names a labelling tool gave them
W, H = 200, 100
BOXES = [(10, 20, 50, 60, "Dead"), (100, 10, 180, 90, "leaf_rust"), (150, 0, 200, 40, "healthy")]
# by hand: cx = (x0 + x1) / 2 / 200, cy = (y0 + y1) / 2 / 100, w = (x1 - x0) / 200, ...
EXPECTED = [
    "2 0.150000 0.400000 0.200000 0.400000",  # Dead: (30/200, 40/100, 40/200, 40/100)
    "1 0.700000 0.500000 0.400000 0.800000",  # leaf_rust: (140/200, 50/100, 80/200, 80/100)
    "0 0.875000 0.200000 0.250000 0.400000",  # healthy: (175/200, 20/100, 50/200, 40/100)
]


def _photo(folder: Path, name: str = "photo.png", size=(W, H)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    path = folder / name
    cv2.imwrite(str(path), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    return path


def _voc(folder: Path) -> Path:
    objects = "".join(
        f"<object><name>{n}</name><difficult>0</difficult><bndbox><xmin>{x0}</xmin>"
        f"<ymin>{y0}</ymin><xmax>{x1}</xmax><ymax>{y1}</ymax></bndbox></object>"
        for x0, y0, x1, y1, n in BOXES)
    path = folder / "photo.xml"
    path.write_text(f"<annotation><folder>x</folder><filename>photo.png</filename><size>"
                    f"<width>{W}</width><height>{H}</height><depth>3</depth></size>{objects}"
                    "</annotation>")
    return path


def _coco(folder: Path) -> Path:
    names = sorted({b[4] for b in BOXES})
    doc = {"images": [{"id": 7, "file_name": "photo.png", "width": W, "height": H}],
           "categories": [{"id": k + 10, "name": n} for k, n in enumerate(names)],
           "annotations": [{"id": k, "image_id": 7, "category_id": names.index(n) + 10,
                            "bbox": [x0, y0, x1 - x0, y1 - y0], "iscrowd": 0}
                           for k, (x0, y0, x1, y1, n) in enumerate(BOXES)]}
    path = folder / "instances.json"
    path.write_text(json.dumps(doc))
    return path


def _cvat(folder: Path) -> Path:
    boxes = "".join(f'<box label="{n}" occluded="0" source="manual" xtl="{x0}" ytl="{y0}" '
                    f'xbr="{x1}" ybr="{y1}" z_order="0"/>' for x0, y0, x1, y1, n in BOXES)
    path = folder / "annotations.xml"
    path.write_text(f'<?xml version="1.0" encoding="utf-8"?><annotations><version>1.1'
                    f'</version><image id="0" name="photo.png" width="{W}" height="{H}">'
                    f'{boxes}<polygon label="Dead" points="1,1;5,5;1,5"/></image></annotations>')
    return path


def _labelstudio(folder: Path) -> Path:
    result = [{"type": "rectanglelabels", "from_name": "label", "to_name": "image",
               "original_width": W, "original_height": H,
               "value": {"x": 100 * x0 / W, "y": 100 * y0 / H, "width": 100 * (x1 - x0) / W,
                         "height": 100 * (y1 - y0) / H, "rotation": 0,
                         "rectanglelabels": [n]}} for x0, y0, x1, y1, n in BOXES]
    tasks = [{"id": 1, "data": {"image": "/data/upload/3/0a1b2c3d-photo.png"},
              "annotations": [{"id": 1, "was_cancelled": True, "result": []},
                              {"id": 2, "result": result}]},
             {"id": 2, "data": {"image": "/data/upload/3/unlabelled.png"}, "annotations": []}]
    path = folder / "export.json"
    path.write_text(json.dumps(tasks))
    return path


def _csv(folder: Path) -> Path:
    path = folder / "boxes.csv"
    path.write_text("image,xmin,ymin,xmax,ymax,label\n" + "".join(
        f"photo.png,{x0},{y0},{x1},{y1},{n}\n" for x0, y0, x1, y1, n in BOXES))
    return path


def _yolo(folder: Path) -> Path:
    root = folder / "yolo"
    names = ["healthy", "Dead", "leaf_rust"]
    (root / "labels" / "train").mkdir(parents=True)
    _photo(root / "images" / "train")
    (root / "data.yaml").write_text(yaml.safe_dump({"names": dict(enumerate(names))}))
    (root / "labels" / "train" / "photo.txt").write_text("".join(
        f"{names.index(n)} {(x0 + x1) / 2 / W} {(y0 + y1) / 2 / H} {(x1 - x0) / W} "
        f"{(y1 - y0) / H}\n" for x0, y0, x1, y1, n in BOXES))
    return root


WRITERS = {"voc": _voc, "coco": _coco, "cvat": _cvat, "labelstudio": _labelstudio,
           "csv": _csv, "yolo": _yolo}


def _labels(root: Path) -> dict[str, list[str]]:
    return {r["frame_id"]: (root / r["label"]).read_text().splitlines() for r in read_index(root)}


@pytest.mark.parametrize("fmt", list(WRITERS))
def test_each_format_imports_into_the_hand_computed_yolo_lines(fmt, tmp_path, capsys):
    source = WRITERS[fmt](tmp_path)
    _photo(tmp_path)
    out = tmp_path / "set"
    assert main(["dataset", "import", str(source), "--out", str(out), "--split", "train"]) == 0
    assert _labels(out) == {"photo": EXPECTED}
    (record,) = read_index(out)
    assert record["source"] == "import" and record["split"] == "train"
    assert (record["width"], record["height"]) == (W, H)
    assert [b[0] for b in record["boxes"]] == [2, 1, 0]
    problems, _ = check_dataset(out)
    # one photo: only the empty val split keeps it from training as it is
    assert problems == ["images/val: no images; Ultralytics needs both train and val"]
    assert "imported 1 images as 1 frames" in capsys.readouterr().out


def test_unknown_class_names_are_one_line_and_map_or_drop(tmp_path, capsys):
    _photo(tmp_path)
    voc = _voc(tmp_path)
    voc.write_text(voc.read_text().replace("<name>healthy</name>", "<name>Alive</name>"))
    out = tmp_path / "set"
    assert main(["dataset", "import", str(voc), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Alive (1)" in err[0] and "--map Alive=" in err[0]
    assert not out.exists()
    assert main(["dataset", "import", str(voc), "--out", str(out), "--map", "alive=healthy",
                 "--split", "train"]) == 0
    assert _labels(out)["photo"] == EXPECTED
    assert main(["dataset", "import", str(voc), "--out", str(out), "--ignore-unknown",
                 "--split", "train"]) == 0
    assert "Alive (1)" in capsys.readouterr().err
    assert _labels(out)["photo"] == EXPECTED[:2]  # re-imported: replaced, not added


def test_slice_windows_follow_sahi_and_end_on_the_edge():
    # 1000 x 500, 640 x 368 tiles, overlap 0.2: step 640 - 128 = 512 across, 368 - 73 = 295
    # down; the second column (512..1152) and row (295..663) are pulled back to the edge
    assert slice_windows(1000, 500, (640, 368), 0.2) == [
        (0, 0, 640, 368), (360, 0, 1000, 368), (0, 132, 640, 500), (360, 132, 1000, 500)]
    assert slice_windows(300, 200, (640, 368), 0.2) == [(0, 0, 300, 200)]


def test_a_tile_cut_through_a_box_keeps_the_visible_part():
    # a dead plant across the first column's right edge (x 640) and the second row's top
    # (y 132), and a sliver: 10 x 10 px visible in the left column, under the floor
    # (0.1 % of 640 x 368 = 235.5 px^2), whole in the right column
    boxes = np.array([[600, 50, 700, 150], [630, 300, 700, 310]], float)
    tiles = tile_boxes(1000, 500, boxes, np.array([2, 1]), (640, 368), 0.2)
    got = {t.window: (t.xyxy.tolist(), t.class_id.tolist(), t.dropped) for t in tiles}
    assert got == {
        (0, 0, 640, 368): ([[600, 50, 640, 150]], [2], 1),  # 40 x 100 visible; sliver out
        (360, 0, 1000, 368): ([[240, 50, 340, 150], [270, 300, 340, 310]], [2, 1], 0),
        (0, 132, 640, 500): ([[600, 0, 640, 18]], [2], 1),  # y 132..150: 40 x 18 = 720
        (360, 132, 1000, 500): ([[240, 0, 340, 18], [270, 168, 340, 178]], [2, 1], 0),
    }


def test_import_tiles_a_large_photo_by_the_same_windows(tmp_path):
    y, x = np.mgrid[0:500, 0:1000]
    smooth = np.dstack([x * 255 // 999, y * 255 // 499, (x + y) * 255 // 1498]).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "ortho.png"), smooth)
    (tmp_path / "ortho.csv").write_text("image,xmin,ymin,xmax,ymax,label\n"
                                        "ortho.png,600,50,700,150,dead\n")
    out = tmp_path / "set"
    assert main(["dataset", "import", str(tmp_path / "ortho.csv"), "--out", str(out),
                 "--tile", "640x368", "--overlap", "0.2"]) == 0
    labels = _labels(out)
    # the left tile holds x 600..640 of the box: centre 620/640, width 40/640; y 50..150
    assert labels["ortho-x0-y0"] == ["2 0.968750 0.271739 0.062500 0.271739"]
    assert labels["ortho-x360-y0"] == ["2 0.453125 0.271739 0.156250 0.271739"]
    assert labels["ortho-x0-y132"] == ["2 0.968750 0.024457 0.062500 0.048913"]
    assert len({r["split"] for r in read_index(out)}) == 1  # one photo, one split
    pixels = cv2.imread(str(tmp_path / "ortho.png"))
    tile = cv2.imread(str(out / read_index(out)[1]["image"]))
    assert tile.shape == (368, 640, 3)
    assert np.abs(tile.astype(int) - pixels[0:368, 360:1000]).mean() < 2  # JPEG of the crop
    assert np.abs(tile.astype(int) - pixels[0:368, 0:640]).mean() > 30  # not another one


class BlobDetector:
    """Bright regions as dead plants, exact to the pixel: the slicing's arithmetic is what
    is tested here, and a learned model's box jitter would hide it."""

    def detect(self, image_bgr: np.ndarray) -> Detections:
        grey = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2GRAY)
        n, _, stats, _ = cv2.connectedComponentsWithStats((grey > 127).astype(np.uint8))
        xywh = stats[1:, :4].astype(float)
        xyxy = np.column_stack([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]])
        return Detections(xyxy, np.full(n - 1, 0.9), np.full(n - 1, 2))


def test_sliced_detection_finds_a_box_across_a_slice_seam_once():
    frame = np.zeros((500, 1000, 3), np.uint8)
    frame[50:150, 600:700] = 255  # across x = 640, the first column's right edge
    frame[400:450, 100:140] = 255  # inside the bottom-left windows only
    for full_frame in (True, False):
        found = detect_sliced(BlobDetector(), frame, (640, 368), 0.2, full_frame=full_frame)
        assert sorted(found.xyxy.tolist()) == [[100, 400, 140, 450], [600, 50, 700, 150]]
    # what the merge is for: the left window's part box overlaps the whole one by
    # 40 x 100 / (100 x 100) = 0.4 IoU, so plain NMS at 0.5 keeps both; by the smaller
    # box's area it is 1.0, and greedy merging keeps one, their union
    part, whole = [600, 50, 640, 150], [600, 50, 700, 150]
    boxes = np.array([part, whole], float)
    assert len(nms(boxes.astype(np.float32), np.array([0.9, 0.8], np.float32),
                   np.array([2, 2]), 0.5)) == 2
    merged = greedy_nmm(Detections(boxes, np.array([0.9, 0.8]), np.array([2, 2])))
    assert merged.xyxy.tolist() == [whole] and merged.confidence.tolist() == [0.9]


# ---------------------------------------------------------------------- the hand-off
# the model answers every 64 x 48 frame with a dead box at (15, 15)-(25, 25) and a
# diseased one at (34, 26)-(46, 34) (input pixels = frame pixels: no letterbox)
PRELABELS = [(20, 20, 10, 10, 2, 0.9), (40, 30, 12, 8, 1, 0.8)]


def _flight(tmp: Path) -> tuple[Path, Path]:
    """A run folder with four frames of AQR 1.5, 3.2, 0 and 2.4 (one of them image-less)."""
    run = tmp / "run"
    model = tmp / "model.onnx"
    model.write_bytes(constant_model(ultralytics_output(PRELABELS, nc=3), size=(64, 48)))
    rng = np.random.default_rng(1)
    with DatasetWriter(run / "dataset", seed=0) as writer:
        for k, aqr in enumerate([1.5, 3.2, 0.0, 2.4]):
            image = None if k == 2 else rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
            writer.write_frame(image, [Box(1, 0.5, 0.5, 0.2, 0.3, k, True)], source="scout",
                               pose={"e": 0}, lat=0.0, lon=0.0, alt_rel=15.0, time_s=float(k),
                               aqr=aqr, mission="t")
    return run, model


QUEUE = ["scout-000002", "scout-000004", "scout-000001"]  # AQR 3.2, 2.4, 1.5


def _export(run: Path, model: Path, fmt: str, out: Path) -> None:
    assert main(["dataset", "export", str(run), "--format", fmt, "--out", str(out),
                 "--model", str(model)]) == 0


def test_export_cvat_is_valid_cvat_xml_in_aqr_order(tmp_path):
    run, model = _flight(tmp_path)
    _export(run, model, "cvat", tmp_path / "out")
    root = ET.parse(tmp_path / "out" / "annotations.xml").getroot()
    assert root.tag == "annotations" and root.findtext("version") == "1.1"
    assert [e.findtext("name") for e in root.iter("label")] == ["healthy", "diseased", "dead"]
    images = root.findall("image")
    assert [i.get("name") for i in images] == [f"{q}.jpg" for q in QUEUE]
    assert [(i.get("width"), i.get("height")) for i in images] == [("64", "48")] * 3
    boxes = [(b.get("label"), *(float(b.get(k)) for k in ("xtl", "ytl", "xbr", "ybr")))
             for b in images[0].findall("box")]
    assert boxes == [("dead", 15, 15, 25, 25), ("diseased", 34, 26, 46, 34)]
    assert all((tmp_path / "out" / "images" / f"{q}.jpg").is_file() for q in QUEUE)


def test_export_labelstudio_is_label_studio_json_with_predictions(tmp_path):
    run, model = _flight(tmp_path)
    _export(run, model, "labelstudio", tmp_path / "out")
    tasks = json.loads((tmp_path / "out" / "tasks.json").read_text())
    assert [t["data"]["frame_id"] for t in tasks] == QUEUE
    assert [t["data"]["image"] for t in tasks] == [f"images/{q}.jpg" for q in QUEUE]
    (prediction,) = tasks[0]["predictions"]
    first = prediction["result"][0]
    assert first["type"] == "rectanglelabels" and first["to_name"] == "image"
    assert (first["original_width"], first["original_height"]) == (64, 48)
    # (15, 15)-(25, 25) in per cent of 64 x 48
    assert first["value"]["x"] == pytest.approx(100 * 15 / 64)
    assert first["value"]["height"] == pytest.approx(100 * 10 / 48)
    assert first["value"]["rectanglelabels"] == ["dead"]
    config = ET.parse(tmp_path / "out" / "labelstudio_config.xml").getroot()
    assert [e.get("value") for e in config.iter("Label")] == ["healthy", "diseased", "dead"]


def test_export_coco_opens_in_pycocotools(tmp_path):
    run, model = _flight(tmp_path)
    _export(run, model, "coco", tmp_path / "out")
    coco = COCO(str(tmp_path / "out" / "instances.json"))
    assert [coco.imgs[i]["file_name"] for i in sorted(coco.getImgIds())] == \
        [f"{q}.jpg" for q in QUEUE]
    assert {c["name"] for c in coco.loadCats(coco.getCatIds())} == {"healthy", "diseased", "dead"}
    dead = coco.getCatIds(catNms=["dead"])
    (ann,) = coco.loadAnns(coco.getAnnIds(imgIds=[1], catIds=dead))
    assert ann["bbox"] == [15, 15, 10, 10] and ann["area"] == 100


def test_round_trip_export_edit_import_changes_exactly_the_edited_labels(tmp_path, capsys):
    run, model = _flight(tmp_path)
    _export(run, model, "cvat", tmp_path / "queue")
    xml = tmp_path / "queue" / "annotations.xml"
    train = tmp_path / "train"
    assert main(["dataset", "import", str(xml), "--out", str(train)]) == 0
    before = _labels(train)
    # a person corrects the second frame's dead box: it is healthy, and 2 px wider
    tree = ET.parse(xml)
    box = tree.getroot().findall("image")[1].find("box")
    box.set("label", "healthy")
    box.set("xbr", "27.00")
    tree.write(xml)
    assert main(["dataset", "import", str(xml), "--out", str(train)]) == 0
    after = _labels(train)
    assert sorted(after) == sorted(before) == sorted(QUEUE)  # the ids kept, none added
    changed = {fid: (before[fid], after[fid]) for fid in QUEUE if before[fid] != after[fid]}
    # (15, 15)-(27, 25) in 64 x 48: cx 21/64, cy 20/48, w 12/64, h 10/48
    assert changed == {"scout-000004": (
        ["2 0.312500 0.416667 0.156250 0.208333", "1 0.625000 0.625000 0.187500 0.166667"],
        ["0 0.328125 0.416667 0.187500 0.208333", "1 0.625000 0.625000 0.187500 0.166667"])}
    assert "3 earlier frames replaced; 3 frames in the dataset" in capsys.readouterr().out
    assert len(read_index(train)) == 3


def test_labelstudio_round_trip_reads_the_corrected_annotation(tmp_path):
    run, model = _flight(tmp_path)
    _export(run, model, "labelstudio", tmp_path / "queue")
    tasks = json.loads((tmp_path / "queue" / "tasks.json").read_text())
    for task in tasks:  # a person accepts the pre-labels, dropping the first frame's dead box
        task["annotations"] = [{"id": 1, "result": task["predictions"][0]["result"]}]
    tasks[0]["annotations"][0]["result"].pop(0)
    (tmp_path / "queue" / "tasks.json").write_text(json.dumps(tasks))
    train = tmp_path / "train"
    assert main(["dataset", "import", str(tmp_path / "queue" / "tasks.json"), "--out",
                 str(train)]) == 0
    labels = _labels(train)
    assert labels["scout-000002"] == ["1 0.625000 0.625000 0.187500 0.166667"]
    assert len(labels["scout-000001"]) == 2


def test_an_entity_bomb_is_refused_before_expansion(tmp_path, capsys):
    _photo(tmp_path)
    bomb = tmp_path / "bomb.xml"
    bomb.write_text('<?xml version="1.0"?><!DOCTYPE a [<!ENTITY x "xxxxxxxxxx">'
                    '<!ENTITY y "&x;&x;&x;&x;&x;&x;&x;&x;&x;&x;">]>'
                    "<annotation><filename>&y;</filename></annotation>")
    assert main(["dataset", "import", str(bomb), "--out", str(tmp_path / "set")]) == 2
    assert "DTDForbidden" in capsys.readouterr().err
    assert not (tmp_path / "set").exists()


def test_read_bounded_allocates_by_the_file_not_the_limit(tmp_path):
    # an import reads each photo under a 1 GiB limit: a 1 kB file must not cost 1 GiB
    path = tmp_path / "small.bin"
    path.write_bytes(b"x" * 1000)
    tracemalloc.start()
    try:
        assert read_bounded(path, 1 << 30) == b"x" * 1000
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20, peak


def test_coco_round_trip_changes_exactly_the_edited_box(tmp_path):
    run, model = _flight(tmp_path)
    _export(run, model, "coco", tmp_path / "queue")
    path = tmp_path / "queue" / "instances.json"
    train = tmp_path / "train"
    assert main(["dataset", "import", str(path), "--out", str(train)]) == 0
    before = _labels(train)
    doc = json.loads(path.read_text())
    last = next(a for a in doc["annotations"] if a["image_id"] == 3 and a["category_id"] == 2)
    last["category_id"] = 3  # the third frame's diseased box is a dead plant
    path.write_text(json.dumps(doc))
    assert main(["dataset", "import", str(path), "--out", str(train)]) == 0
    after = _labels(train)
    assert sorted(after) == sorted(QUEUE)
    changed = {fid for fid in QUEUE if before[fid] != after[fid]}
    assert changed == {"scout-000001"}
    assert after["scout-000001"] == ["2 0.312500 0.416667 0.156250 0.208333",
                                     "2 0.625000 0.625000 0.187500 0.166667"]
