"""Box labels as labelling tools write them, read into one form: image name, size, boxes.

Pascal VOC XML (one file per image, or a folder of them), COCO JSON, CVAT for images 1.1
XML, Label Studio JSON (its export: a list of tasks), CSV (``image,xmin,ymin,xmax,ymax,
label``, DeepForest's ``image_path`` accepted) and a YOLO folder (``data.yaml``,
``classes.txt`` or ``obj.names`` for the names). Boxes come out in the image's pixels,
``x0 y0 x1 y1`` with the far edge exclusive, as VOC, COCO, CVAT and DeepForest write
them. These are untrusted files: read with a size limit (``read_bounded``), XML through
defusedxml with DTDs and entities refused, and every malformed field is a
``DatasetError`` naming the file and the field.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from urllib.parse import unquote, urlparse
from xml.etree.ElementTree import Element, ParseError

import defusedxml.ElementTree as safe_xml
import yaml
from defusedxml import DefusedXmlException
from PIL import Image, UnidentifiedImageError

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.dataset.check import IMAGE_SUFFIXES, label_line_problem
from aqr_field.dataset.layout import short_repr
from aqr_field.errors import DatasetError

__all__ = ["FORMATS", "LabelledBox", "ImageLabels", "read_annotations", "detect_format",
           "image_size", "image_key"]

FORMATS = ("voc", "coco", "cvat", "labelstudio", "csv", "yolo")
MAX_ANNOTATION_BYTES = 256 << 20  # a COCO file of ~1 M boxes; /dev/zero is refused
MAX_NAMES_BYTES = 1 << 20


@dataclass(frozen=True)
class LabelledBox:
    """One box in image pixels (``x1``, ``y1`` exclusive) with the tool's class name."""

    x0: float
    y0: float
    x1: float
    y1: float
    name: str


@dataclass
class ImageLabels:
    """An image's labels as one annotation file gives them.

    ``image``: the name the file gives (a path relative to it, or a URL's last part);
    ``width``/``height``: the size it declares (None: not stated, read from the image);
    ``where``: the file and element, for errors.
    """

    image: str
    width: int | None
    height: int | None
    where: str
    boxes: list[LabelledBox] = field(default_factory=list)


# -------------------------------------------------------------------- reading a file
def _read(path: Path) -> bytes:
    try:
        return read_bounded(path, MAX_ANNOTATION_BYTES)
    except (OSError, FileRefused) as err:
        reason = err.strerror if isinstance(err, OSError) and err.strerror else err
        raise DatasetError(f"{path}: cannot read ({reason})") from None


def _xml(path: Path) -> Element:
    try:
        return safe_xml.fromstring(_read(path), forbid_dtd=True)
    except DefusedXmlException as err:
        raise DatasetError(f"{path}: refused ({type(err).__name__}: DTDs and entities are "
                           "not read in an annotation file)") from None
    except ParseError as err:
        raise DatasetError(f"{path}: not well-formed XML ({err})") from None


def _json(path: Path) -> object:
    try:
        return json.loads(_read(path))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        reason = getattr(err, "msg", None) or "not UTF-8"
        raise DatasetError(f"{path}: not valid JSON ({reason})") from None
    except RecursionError:
        raise DatasetError(f"{path}: not valid JSON (nested too deeply)") from None


def _number(value: object, where: str) -> float:
    """A finite number from a JSON number or an XML/CSV string, else the field's error."""
    if isinstance(value, bool):
        raise DatasetError(f"{where}: {value!r} is not a number")
    try:
        number = float(value.strip() if isinstance(value, str) else value)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {short_repr(value)} is not a number") from None
    if not math.isfinite(number):
        raise DatasetError(f"{where}: {value!r} is not a finite number")
    return number


def _size(value: object, where: str) -> int:
    number = _number(value, where)
    if number != int(number) or number < 1:
        raise DatasetError(f"{where}: {short_repr(value)} is not a whole number of pixels >= 1")
    return int(number)


def _name(value: object, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise DatasetError(f"{where}: {short_repr(value)} is not a non-empty name")
    return value.strip()


def _box(x0: float, y0: float, x1: float, y1: float, name: str, where: str) -> LabelledBox:
    if not (x1 > x0 and y1 > y0):
        raise DatasetError(f"{where}: box {x0:g},{y0:g}..{x1:g},{y1:g} has no area "
                           "(max must exceed min)")
    return LabelledBox(x0, y0, x1, y1, name)


def _text(element: Element, tag: str, where: str) -> str:
    child = element.find(tag)
    if child is None or child.text is None:
        raise DatasetError(f"{where}/{tag}: missing")
    return child.text


def _attr(element: Element, key: str, where: str) -> str:
    value = element.get(key)
    if value is None:
        raise DatasetError(f"{where}: attribute {key} missing")
    return value


# -------------------------------------------------------------------------- formats
def read_voc(path: Path) -> list[ImageLabels]:
    """One Pascal VOC ``<annotation>``: ``filename``, ``size``, ``object/name``, ``bndbox``."""
    root = _xml(path)
    where = str(path)
    if root.tag != "annotation":
        raise DatasetError(f"{where}: root element <{root.tag}> is not <annotation> (VOC)")
    image = _name(_text(root, "filename", where), f"{where}: filename")
    size = root.find("size")
    width = height = None
    if size is not None:
        width = _size(_text(size, "width", f"{where}: size"), f"{where}: size/width")
        height = _size(_text(size, "height", f"{where}: size"), f"{where}: size/height")
    labels = ImageLabels(image, width, height, where)
    for k, obj in enumerate(root.findall("object")):
        at = f"{where}: object[{k}]"
        name = _name(_text(obj, "name", at), f"{at}/name")
        bnd = obj.find("bndbox")
        if bnd is None:
            raise DatasetError(f"{at}/bndbox: missing")
        x0, y0, x1, y1 = (_number(_text(bnd, t, f"{at}/bndbox"), f"{at}/bndbox/{t}")
                          for t in ("xmin", "ymin", "xmax", "ymax"))
        labels.boxes.append(_box(x0, y0, x1, y1, name, f"{at}/bndbox"))
    return [labels]


def read_cvat(path: Path) -> list[ImageLabels]:
    """CVAT for images 1.1: ``<image name width height>`` holding ``<box label xtl ytl xbr
    ybr>``; other shapes (polygons, points, tracks) are not boxes and are not read."""
    root = _xml(path)
    where = str(path)
    if root.tag != "annotations":
        raise DatasetError(f"{where}: root element <{root.tag}> is not <annotations> (CVAT)")
    out = []
    for k, image in enumerate(root.findall("image")):
        at = f"{where}: image[{k}]"
        labels = ImageLabels(_name(_attr(image, "name", at), f"{at}/name"),
                             _size(_attr(image, "width", at), f"{at}/width"),
                             _size(_attr(image, "height", at), f"{at}/height"), at)
        for j, box in enumerate(image.findall("box")):
            bt = f"{at}/box[{j}]"
            name = _name(_attr(box, "label", bt), f"{bt}/label")
            x0, y0, x1, y1 = (_number(_attr(box, a, bt), f"{bt}/{a}")
                              for a in ("xtl", "ytl", "xbr", "ybr"))
            labels.boxes.append(_box(x0, y0, x1, y1, name, bt))
        out.append(labels)
    return out


def _items(doc: dict, key: str, where: str) -> list:
    value = doc.get(key)
    if not isinstance(value, list):
        raise DatasetError(f"{where}: {key} is not a list")
    return value


def read_coco(path: Path) -> list[ImageLabels]:
    """COCO detection JSON: ``images`` (id, file_name, width, height), ``categories`` (id,
    name), ``annotations`` (image_id, category_id, bbox ``[x, y, w, h]``)."""
    doc = _json(path)
    where = str(path)
    if not isinstance(doc, dict):
        raise DatasetError(f"{where}: not a COCO object (images, annotations, categories)")
    names = {}
    for k, cat in enumerate(_items(doc, "categories", where)):
        at = f"{where}: categories[{k}]"
        if not isinstance(cat, dict) or "id" not in cat:
            raise DatasetError(f"{at}: not an object with id and name")
        names[cat["id"]] = _name(cat.get("name"), f"{at}/name")
    images = {}
    for k, img in enumerate(_items(doc, "images", where)):
        at = f"{where}: images[{k}]"
        if not isinstance(img, dict) or "id" not in img:
            raise DatasetError(f"{at}: not an object with id, file_name, width, height")
        if img["id"] in images:
            raise DatasetError(f"{at}/id: {short_repr(img['id'])} repeats an earlier image")
        images[img["id"]] = ImageLabels(_name(img.get("file_name"), f"{at}/file_name"),
                                        _size(img.get("width"), f"{at}/width"),
                                        _size(img.get("height"), f"{at}/height"), at)
    for k, ann in enumerate(_items(doc, "annotations", where)):
        at = f"{where}: annotations[{k}]"
        if not isinstance(ann, dict):
            raise DatasetError(f"{at}: not an object")
        try:
            labels = images[ann.get("image_id")]
        except (KeyError, TypeError):
            raise DatasetError(f"{at}/image_id: {short_repr(ann.get('image_id'))} is no "
                               "image of the file") from None
        try:
            name = names[ann.get("category_id")]
        except (KeyError, TypeError):
            raise DatasetError(f"{at}/category_id: {short_repr(ann.get('category_id'))} is "
                               "no category of the file") from None
        bbox = ann.get("bbox")
        if not isinstance(bbox, list) or len(bbox) != 4:
            raise DatasetError(f"{at}/bbox: {short_repr(bbox)} is not [x, y, width, height]")
        x, y, w, h = (_number(v, f"{at}/bbox") for v in bbox)
        labels.boxes.append(_box(x, y, x + w, y + h, name, f"{at}/bbox"))
    return list(images.values())


def _task_image(task: dict, at: str) -> str:
    data = task.get("data")
    if not isinstance(data, dict):
        raise DatasetError(f"{at}/data: not an object")
    ref = data.get("image")
    if ref is None:
        refs = [v for v in data.values() if isinstance(v, str)]
        ref = refs[0] if len(refs) == 1 else None
    ref = _name(ref, f"{at}/data/image")
    parsed = urlparse(ref)
    # local-files storage names the file in ?d=...; uploads and URLs in the path
    query = dict(p.split("=", 1) for p in parsed.query.split("&") if "=" in p)
    return unquote(query.get("d") or parsed.path or ref)


def read_labelstudio(path: Path) -> list[ImageLabels]:
    """Label Studio's JSON export: a list of tasks, each ``data.image`` and ``annotations``
    (the last one not cancelled is read); ``rectanglelabels`` results give boxes in per
    cent of ``original_width``/``original_height``. Tasks nobody labelled are left out."""
    doc = _json(path)
    where = str(path)
    if isinstance(doc, dict):
        doc = [doc]
    if not isinstance(doc, list):
        raise DatasetError(f"{where}: not a list of Label Studio tasks")
    out = []
    for k, task in enumerate(doc):
        at = f"{where}: task[{k}]"
        if not isinstance(task, dict):
            raise DatasetError(f"{at}: not an object")
        image = _task_image(task, at)
        annotations = task.get("annotations", [])
        if not isinstance(annotations, list):
            raise DatasetError(f"{at}/annotations: not a list")
        done = [(j, a) for j, a in enumerate(annotations)
                if isinstance(a, dict) and not a.get("was_cancelled")]
        if not done:
            continue
        j, annotation = done[-1]
        results = annotation.get("result")
        if not isinstance(results, list):
            raise DatasetError(f"{at}/annotations[{j}]/result: not a list")
        labels = ImageLabels(image, None, None, at)
        for r, result in enumerate(results):
            rt = f"{at}/annotations[{j}]/result[{r}]"
            if not isinstance(result, dict):
                raise DatasetError(f"{rt}: not an object")
            if result.get("type") not in ("rectanglelabels", "rectangle"):
                continue
            value = result.get("value")
            if not isinstance(value, dict):
                raise DatasetError(f"{rt}/value: not an object")
            width = _size(result.get("original_width"), f"{rt}/original_width")
            height = _size(result.get("original_height"), f"{rt}/original_height")
            if labels.width not in (None, width) or labels.height not in (None, height):
                raise DatasetError(f"{rt}/original_width: {width}x{height} differs from the "
                                   f"task's {labels.width}x{labels.height}")
            labels.width, labels.height = width, height
            rotation = _number(value.get("rotation", 0), f"{rt}/value/rotation")
            if rotation % 360:
                raise DatasetError(f"{rt}/value/rotation: {rotation:g} deg; only upright "
                                   "boxes can be YOLO labels")
            names = value.get("rectanglelabels") or value.get("labels")
            if not isinstance(names, list) or len(names) != 1:
                raise DatasetError(f"{rt}/value/rectanglelabels: {short_repr(names)} is not "
                                   "one label")
            x, y, w, h = (_number(value.get(key), f"{rt}/value/{key}")
                          for key in ("x", "y", "width", "height"))
            labels.boxes.append(_box(x / 100 * width, y / 100 * height, (x + w) / 100 * width,
                                     (y + h) / 100 * height, _name(names[0], f"{rt}/value/"
                                     "rectanglelabels"), f"{rt}/value"))
        out.append(labels)
    return out


def read_csv(path: Path) -> list[ImageLabels]:
    """``image,xmin,ymin,xmax,ymax,label`` rows, one per box (DeepForest's ``image_path``
    column too); an image's rows are grouped, a row of zeros is an image without boxes."""
    try:
        text = _read(path).decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: not UTF-8 text") from None
    rows = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (rows.fieldnames or [])]
    image_key = "image" if "image" in header else "image_path"
    missing = [k for k in (image_key, "xmin", "ymin", "xmax", "ymax", "label") if k not in header]
    if missing:
        raise DatasetError(f"{path}: header {','.join(header)[:80]!r} lacks "
                           f"{', '.join(missing)} (image,xmin,ymin,xmax,ymax,label)")
    rows.fieldnames = header
    images: dict[str, ImageLabels] = {}
    try:
        for row in rows:
            at = f"{path}:{rows.line_num}"
            if None in row or any(row[k] is None for k in header):
                raise DatasetError(f"{at}: expected {len(header)} fields")
            image = _name(row[image_key], f"{at}: {image_key}")
            labels = images.setdefault(image, ImageLabels(image, None, None, f"{path}"))
            x0, y0, x1, y1 = (_number(row[k], f"{at}: {k}") for k in ("xmin", "ymin", "xmax",
                                                                        "ymax"))
            if x0 == y0 == x1 == y1 == 0:
                continue
            labels.boxes.append(_box(x0, y0, x1, y1, _name(row["label"], f"{at}: label"), at))
    except csv.Error as err:
        raise DatasetError(f"{path}:{rows.line_num}: not CSV ({err})") from None
    return list(images.values())


def _yolo_names(folder: Path) -> list[str]:
    data = folder / "data.yaml"
    if data.is_file():
        try:
            doc = yaml.safe_load(read_bounded(data, MAX_NAMES_BYTES).decode("utf-8"))
        except (OSError, FileRefused, UnicodeDecodeError, yaml.YAMLError, RecursionError) as err:
            raise DatasetError(f"{data}: cannot read ({str(err).splitlines()[0]})") from None
        names = doc.get("names") if isinstance(doc, dict) else None
        if isinstance(names, dict) and sorted(names) == list(range(len(names))):
            names = [names[i] for i in range(len(names))]
        if not isinstance(names, list) or not names:
            raise DatasetError(f"{data}: names {short_repr(names)} is not a list or a "
                               "0..n-1 mapping of class names")
        return [_name(n, f"{data}: names[{i}]") for i, n in enumerate(names)]
    for listing in ("classes.txt", "obj.names"):
        path = folder / listing
        if path.is_file():
            try:
                text = read_bounded(path, MAX_NAMES_BYTES).decode("utf-8")
            except (OSError, FileRefused, UnicodeDecodeError) as err:
                raise DatasetError(f"{path}: cannot read ({err})") from None
            return [line.strip() for line in text.splitlines() if line.strip()]
    raise DatasetError(f"{folder}: no data.yaml, classes.txt or obj.names naming the classes")


def _yolo_label_path(image: Path, folder: Path) -> Path:
    """Ultralytics' rule: the last ``images`` folder becomes ``labels``; else beside it."""
    parts = image.relative_to(folder).parts
    if "images" in parts[:-1]:
        k = len(parts) - 1 - parts[::-1].index("images")
        return folder.joinpath(*parts[:k], "labels", *parts[k + 1:]).with_suffix(".txt")
    return image.with_suffix(".txt")


def read_yolo(folder: Path) -> list[ImageLabels]:
    """A YOLO folder: every image under it with its ``.txt`` (none: no boxes)."""
    names = _yolo_names(folder)
    out = []
    for image in sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES):
        label = _yolo_label_path(image, folder)
        width, height = image_size(image)
        labels = ImageLabels(str(image.relative_to(folder)), width, height, str(label))
        if label.is_file():
            try:
                text = read_bounded(label, MAX_NAMES_BYTES).decode("utf-8")
            except (OSError, FileRefused, UnicodeDecodeError) as err:
                raise DatasetError(f"{label}: cannot read ({err})") from None
            seen: set[tuple] = set()
            for number, line in enumerate(text.splitlines(), start=1):
                if not line.strip():
                    continue
                found = label_line_problem(line, len(names), seen)
                if isinstance(found, str):
                    raise DatasetError(f"{label}:{number}: {found}")
                cx, cy, w, h = (float(v) for v in line.split()[1:])
                labels.boxes.append(LabelledBox((cx - w / 2) * width, (cy - h / 2) * height,
                                                (cx + w / 2) * width, (cy + h / 2) * height,
                                                names[found]))
        out.append(labels)
    return out


_READERS = {"voc": read_voc, "coco": read_coco, "cvat": read_cvat,
            "labelstudio": read_labelstudio, "csv": read_csv, "yolo": read_yolo}


def detect_format(path: Path) -> str:
    """The format of ``path`` from its kind and first bytes (a folder: YOLO, or VOC files)."""
    if path.is_dir():
        if any((path / n).is_file() for n in ("data.yaml", "classes.txt", "obj.names")):
            return "yolo"
        if any(path.glob("*.xml")):
            return "voc"
        raise DatasetError(f"{path}: a folder with neither YOLO names (data.yaml, classes.txt, "
                           "obj.names) nor VOC .xml files; name the files or pass --format")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".xml":
        head = _read(path)[:4096].decode("utf-8", "replace")
        return "cvat" if "<annotations" in head else "voc"
    if suffix == ".json":
        head = _read(path).lstrip()[:1]
        return "labelstudio" if head == b"[" else "coco"
    raise DatasetError(f"{path}: cannot tell the format from {suffix or 'no suffix'!r}; "
                       f"pass --format ({', '.join(FORMATS)})")


def read_annotations(paths: Iterable[Path], fmt: str | None = None) -> list[ImageLabels]:
    """Every image's labels in the files (a VOC folder: its ``.xml`` files), in order."""
    out = []
    for path in map(Path, paths):
        if not path.exists():
            raise DatasetError(f"{path}: no such file or folder")
        kind = fmt or detect_format(path)
        if kind not in _READERS:
            raise DatasetError(f"--format: {kind!r} is not one of {', '.join(FORMATS)}")
        if kind == "voc" and path.is_dir():
            for xml in sorted(path.glob("*.xml")):
                out += read_voc(xml)
        elif kind == "yolo":
            if not path.is_dir():
                raise DatasetError(f"{path}: a YOLO import is a folder (images, labels, names)")
            out += read_yolo(path)
        elif path.is_dir():
            raise DatasetError(f"{path}: a folder; {kind} annotations are one file")
        else:
            out += _READERS[kind](path)
    return out


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from the image's header, without decoding its pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as err:
        raise DatasetError(f"{path}: not a readable image ({err})") from None


def image_key(name: str) -> str:
    """The last part of an annotation's image name (a path or URL), the upload prefix off."""
    return PurePosixPath(name.replace("\\", "/")).name
