"""A flight's frames out to a labelling tool, best AQR first, the model's boxes pre-labelled.

The paper's loop made real: the frames a flight wrote (its ``dataset/index.jsonl``) go
to a person in the order they are worth most to the detector, the highest AQR first
(the frames the capture drone framed best), each with the detector's boxes for the
person to correct rather than draw. The corrected file comes back through ``aqr-fly
dataset import`` and replaces those frames' labels in a training set: the images keep
their frame ids as file names (``scout-000012.jpg``).

Written: ``images/`` (the frames, copied), the annotation file (CVAT for images 1.1
``annotations.xml``, Label Studio ``tasks.json`` with its ``labelstudio_config.xml``, or
COCO ``instances.json``) and ``queue.csv`` (rank, frame, AQR, pre-label count).
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2

from aqr_field.atomic_io import write_atomic
from aqr_field.dataset.layout import INDEX, member_path, read_index
from aqr_field.errors import DatasetError
from aqr_field.perception.detections import CLASS_NAMES, Detections

__all__ = ["EXPORT_FORMATS", "export_frames", "labelling_queue", "dataset_of"]

EXPORT_FORMATS = {"cvat": "annotations.xml", "labelstudio": "tasks.json",
                  "coco": "instances.json"}
LABELSTUDIO_CONFIG = "labelstudio_config.xml"
QUEUE = "queue.csv"
_COLOURS = ("#33a02c", "#ff7f00", "#e31a1c")  # healthy, diseased, dead in CVAT


@dataclass(frozen=True)
class QueuedFrame:
    rank: int
    frame_id: str
    aqr: float
    image: Path  # in the source dataset
    name: str  # file name in the export's images/


def dataset_of(path: str | Path) -> Path:
    """The dataset folder of a run (``RUN/dataset``) or the dataset folder itself."""
    path = Path(path)
    for root in (path / "dataset", path):
        if (root / INDEX).is_file():
            return root
    raise DatasetError(f"{path}: no {INDEX} here or in {path / 'dataset'} (a run or dataset "
                       "folder)")


def labelling_queue(root: Path, limit: int | None = None) -> list[QueuedFrame]:
    """The dataset's frames with pixels, highest AQR first (ties: the order flown)."""
    records = [r for r in read_index(root) if r.get("image")]
    records.sort(key=lambda r: -float(r["aqr"]))
    queue = []
    for rank, record in enumerate(records[:limit], start=1):
        image = member_path(root, record["image"])
        if not image.is_file():
            raise DatasetError(f"{root / INDEX}: frame {record['frame_id']}: image "
                               f"{record['image']} does not exist")
        queue.append(QueuedFrame(rank, record["frame_id"], float(record["aqr"]), image,
                                 image.name))
    return queue


def _cvat(queue, sizes, found, task: str) -> bytes:
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    meta = ET.SubElement(ET.SubElement(root, "meta"), "task")
    ET.SubElement(meta, "name").text = task
    ET.SubElement(meta, "size").text = str(len(queue))
    ET.SubElement(meta, "mode").text = "annotation"
    labels = ET.SubElement(meta, "labels")
    for name, colour in zip(CLASS_NAMES, _COLOURS, strict=True):
        label = ET.SubElement(labels, "label")
        ET.SubElement(label, "name").text = name
        ET.SubElement(label, "color").text = colour
        ET.SubElement(label, "type").text = "rectangle"
        ET.SubElement(label, "attributes")
    for k, (frame, (w, h), dets) in enumerate(zip(queue, sizes, found, strict=True)):
        image = ET.SubElement(root, "image", id=str(k), name=frame.name, width=str(w),
                              height=str(h))
        for (x0, y0, x1, y1), cls in zip(dets.xyxy, dets.class_id, strict=True):
            ET.SubElement(image, "box", label=CLASS_NAMES[cls], source="auto", occluded="0",
                          xtl=f"{x0:.2f}", ytl=f"{y0:.2f}", xbr=f"{x1:.2f}", ybr=f"{y1:.2f}",
                          z_order="0")
    ET.indent(root)
    return b'<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="utf-8")


def _labelstudio(queue, sizes, found, model: str, image_root: str) -> bytes:
    tasks = []
    for frame, (w, h), dets in zip(queue, sizes, found, strict=True):
        results = [{
            "id": f"{frame.frame_id}-{j}", "type": "rectanglelabels", "from_name": "label",
            "to_name": "image", "original_width": w, "original_height": h,
            "image_rotation": 0, "score": round(float(score), 4),
            "value": {"x": 100 * x0 / w, "y": 100 * y0 / h, "width": 100 * (x1 - x0) / w,
                      "height": 100 * (y1 - y0) / h, "rotation": 0,
                      "rectanglelabels": [CLASS_NAMES[cls]]},
        } for j, ((x0, y0, x1, y1), score, cls) in enumerate(zip(dets.xyxy, dets.confidence,
                                                                  dets.class_id, strict=True))]
        mean = float(dets.confidence.mean()) if len(dets) else 0.0
        tasks.append({"data": {"image": image_root + frame.name, "frame_id": frame.frame_id,
                               "aqr": frame.aqr, "rank": frame.rank},
                      "predictions": [{"model_version": model, "score": round(mean, 4),
                                       "result": results}]})
    return json.dumps(tasks, indent=1).encode()


def _coco(queue, sizes, found) -> bytes:
    images, annotations = [], []
    for frame, (w, h), dets in zip(queue, sizes, found, strict=True):
        images.append({"id": frame.rank, "file_name": frame.name, "width": w, "height": h})
        for (x0, y0, x1, y1), score, cls in zip(dets.xyxy, dets.confidence, dets.class_id,
                                                strict=True):
            bw, bh = float(x1 - x0), float(y1 - y0)
            annotations.append({"id": len(annotations) + 1, "image_id": frame.rank,
                                "category_id": int(cls) + 1,
                                "bbox": [round(float(x0), 2), round(float(y0), 2),
                                         round(bw, 2), round(bh, 2)],
                                "area": round(bw * bh, 2), "iscrowd": 0,
                                "score": round(float(score), 4)})
    categories = [{"id": k + 1, "name": n, "supercategory": "plant"}
                  for k, n in enumerate(CLASS_NAMES)]
    return json.dumps({"info": {"description": "aqr-fly dataset export: model pre-labels, "
                                               "highest AQR first"},
                       "images": images, "annotations": annotations,
                       "categories": categories}, indent=1).encode()


def _labelstudio_config() -> bytes:
    labels = "".join(f'    <Label value="{n}" background="{c}"/>\n'
                     for n, c in zip(CLASS_NAMES, _COLOURS, strict=True))
    return ('<View>\n  <Image name="image" value="$image" zoom="true"/>\n'
            f'  <RectangleLabels name="label" toName="image">\n{labels}'
            '  </RectangleLabels>\n</View>\n').encode()


def export_frames(source: str | Path, out: str | Path, fmt: str, detector, *,
                  model_name: str = "detector", limit: int | None = None,
                  image_root: str = "images/") -> dict:
    """Write the labelling hand-off of ``source``'s frames to the new folder ``out``.

    ``detector``: anything with ``detect(bgr) -> Detections`` (``OnnxDetector``, or a
    ``SlicedDetector`` for large frames). ``image_root``: Label Studio's URL prefix of
    the copied images (how its storage serves ``images/``).
    """
    if fmt not in EXPORT_FORMATS:
        raise DatasetError(f"--format: {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
    root = dataset_of(source)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out}: already exists; name a new folder")
    queue = labelling_queue(root, limit)
    if not queue:
        raise DatasetError(f"{root}: no frames with images to export")
    sizes, found = [], []
    for frame in queue:
        image = cv2.imread(str(frame.image), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{frame.image}: not a readable image")
        sizes.append((image.shape[1], image.shape[0]))
        dets = detector.detect(image)
        found.append(Detections(dets.xyxy, dets.confidence, dets.class_id.astype(int)))
    try:
        (out / "images").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(f"{out}: cannot make the folder ({err.strerror or err})") from None
    for frame in queue:
        shutil.copyfile(frame.image, out / "images" / frame.name)
    if fmt == "cvat":
        document = _cvat(queue, sizes, found, task=f"{root.resolve().parent.name} AQR queue")
    elif fmt == "labelstudio":
        document = _labelstudio(queue, sizes, found, model_name, image_root)
        write_atomic(out / LABELSTUDIO_CONFIG, _labelstudio_config())
    else:
        document = _coco(queue, sizes, found)
    text = io.StringIO()
    rows = csv.writer(text, lineterminator="\n")
    rows.writerow(["rank", "frame_id", "aqr", "image", "prelabels"])
    for frame, dets in zip(queue, found, strict=True):
        rows.writerow([frame.rank, frame.frame_id, f"{frame.aqr:.4f}",
                       f"images/{frame.name}", len(dets)])
    write_atomic(out / QUEUE, text.getvalue().encode())
    write_atomic(out / EXPORT_FORMATS[fmt], document)
    return {"frames": len(queue), "prelabels": sum(len(d) for d in found),
            "file": str(out / EXPORT_FORMATS[fmt]), "aqr_first": queue[0].aqr,
            "aqr_last": queue[-1].aqr}
