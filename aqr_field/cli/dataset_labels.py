"""``aqr-fly dataset import|export``: a user's labelled photos in, a flight's frames out to
a labelling tool (pre-labelled by the detector, best AQR first) and back."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from aqr_field.cli.argtypes import number_between, whole_number
from aqr_field.dataset.annotations import FORMATS
from aqr_field.dataset.export import EXPORT_FORMATS, export_frames
from aqr_field.dataset.importer import import_annotations
from aqr_field.errors import ConfigError
from aqr_field.perception.detections import CLASS_NAMES

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "policies" / "detector.onnx"


def tile_size(text: str) -> tuple[int, int]:
    """``WxH`` in pixels, each side 32..8192."""
    m = re.fullmatch(r"\s*(\d{1,5})\s*[xX]\s*(\d{1,5})\s*", text)
    if not m or not all(32 <= int(v) <= 8192 for v in m.groups()):
        raise argparse.ArgumentTypeError(f"{text!r} is not WxH with sides of 32-8192 px "
                                         "(e.g. 640x368)")
    return int(m.group(1)), int(m.group(2))


def class_mapping(text: str) -> tuple[str, int]:
    """``NAME=CLASS`` with CLASS one of the project's classes."""
    name, sep, target = text.rpartition("=")
    if not sep or not name.strip() or target.strip().lower() not in CLASS_NAMES:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME={'|'.join(CLASS_NAMES)}")
    return name.strip(), CLASS_NAMES.index(target.strip().lower())


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``import`` and ``export`` to ``aqr-fly dataset``'s actions."""
    imp = sub.add_parser(
        "import",
        help="add labelled photos (VOC, COCO, CVAT, Label Studio, CSV, YOLO) to a dataset",
        description="Read box labels from the files labelling tools write, map their class "
        "names onto healthy/diseased/dead by the detector's word map, tile large images "
        "and write them into a YOLO dataset (new or existing: an image imported again "
        "replaces its frames). Everything is checked before anything is written.",
    )
    imp.add_argument("sources", nargs="+", metavar="FILE",
                     help="annotation files, a folder of VOC .xml files, or a YOLO folder")
    imp.add_argument("--out", required=True, metavar="DIR", help="dataset folder to add to")
    imp.add_argument("--format", choices=FORMATS, default=None,
                     help="default: told from the file (suffix and first element)")
    imp.add_argument("--images", metavar="DIR",
                     help="where the images are (default: beside each annotation file)")
    imp.add_argument("--tile", type=tile_size, metavar="WxH",
                     help="cut images larger than this into tiles (e.g. 640x368)")
    imp.add_argument("--overlap", type=number_between(0.0, 0.9), default=0.2, metavar="F",
                     help="tile overlap, share of a side (default 0.2)")
    imp.add_argument("--map", type=class_mapping, action="append", default=[],
                     metavar="NAME=CLASS", help="class name onto healthy, diseased or dead "
                     "(repeatable; wins over the word map)")
    imp.add_argument("--ignore-unknown", action="store_true",
                     help="leave out boxes whose class name maps to nothing")
    imp.add_argument("--split", choices=["train", "val"],
                     help="put every imported frame in this split (default: by image hash)")
    imp.add_argument("--val-frac", type=number_between(0.0, 0.9), default=0.2,
                     help="share of images hashed to val (default 0.2)")
    imp.add_argument("--seed", type=int, default=0, help="seed of the split hash (default 0)")
    imp.set_defaults(func=run_import)

    exp = sub.add_parser(
        "export",
        help="a run's frames to CVAT, Label Studio or COCO, best AQR first, with pre-labels",
        description="The labelling queue: the frames of RUN (its dataset/) or a dataset, "
        "highest AQR first, with the detector's boxes as pre-labels, written to a new "
        "folder with the images. Import the corrected file back with `dataset import`.",
    )
    exp.add_argument("source", metavar="RUN", help="run folder (holds dataset/) or dataset")
    exp.add_argument("--format", required=True, choices=list(EXPORT_FORMATS))
    exp.add_argument("--out", required=True, metavar="DIR", help="new folder")
    exp.add_argument("--model", default=str(DEFAULT_MODEL), metavar="MODEL.onnx",
                     help="detector for the pre-labels (default policies/detector.onnx)")
    exp.add_argument("--conf", type=number_between(0.01, 0.99), default=0.25,
                     help="pre-label score threshold (default 0.25)")
    exp.add_argument("--slice", type=tile_size, metavar="WxH",
                     help="run the detector sliced over frames larger than this, merged")
    exp.add_argument("--overlap", type=number_between(0.0, 0.9), default=0.2, metavar="F",
                     help="slice overlap (default 0.2)")
    exp.add_argument("--limit", type=whole_number(1), metavar="N", help="first N of the queue")
    exp.add_argument("--image-root", default="images/", metavar="URL",
                     help="Label Studio: prefix of the image paths (default images/)")
    exp.set_defaults(func=run_export)


def run_import(args: argparse.Namespace) -> int:
    overrides = {}
    for name, cid in args.map:
        if overrides.get(name.lower(), cid) != cid:
            raise ConfigError(f"--map: {name} is mapped twice, to different classes")
        overrides[name.lower()] = cid
    s = import_annotations(args.sources, args.out, fmt=args.format, images_dir=args.images,
                           tile=args.tile, overlap=args.overlap, class_map=overrides,
                           ignore_unknown=args.ignore_unknown, split=args.split,
                           val_frac=args.val_frac, seed=args.seed)
    if s["ignored"]:
        left = ", ".join(f"{n} ({c})" for n, c in sorted(s["ignored"].items()))
        print(f"warning: left out boxes of unknown class names: {left}", file=sys.stderr)
    boxes = ", ".join(f"{n} {c}" for n, c in s["boxes"].items())
    tiles = f" ({s['tiles']} tiles)" if s["tiles"] else ""
    print(f"imported {s['images']} images as {s['frames_written']} frames{tiles} into "
          f"{args.out}: boxes {boxes}; {s['dropped_slivers']} cut slivers under the floor "
          f"dropped; {s['replaced']} earlier frames replaced; {s['frames_in_dataset']} frames "
          "in the dataset")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from aqr_field.perception.detector import OnnxDetector
    from aqr_field.perception.slicing import SlicedDetector

    detector = OnnxDetector(args.model, conf=args.conf)
    if args.slice:
        detector = SlicedDetector(detector, args.slice, args.overlap)
    s = export_frames(args.source, args.out, args.format, detector,
                      model_name=Path(args.model).name, limit=args.limit,
                      image_root=args.image_root)
    print(f"wrote {s['file']}: {s['frames']} frames, AQR {s['aqr_first']:.2f} first to "
          f"{s['aqr_last']:.2f} last, {s['prelabels']} pre-labels; images in "
          f"{Path(args.out) / 'images'}")
    return 0
