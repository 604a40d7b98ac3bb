"""``aqr-fly detector train|eval``: train the default scout detector, score any ONNX detector.

``train`` writes the model (``--out``, ONNX in the Ultralytics layout) and a run folder
(``--run-dir``): ``command.txt``, ``config.json``, ``epochs.csv``, ``metrics.json``
(the exported model scored on the val splits by onnxruntime) and
``plots/detector_curves.png``. torch enters only inside ``run_train``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import shlex
import time
from datetime import datetime, timezone
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from aqr_field.atomic_io import write_atomic
from aqr_field.cli.argtypes import number_between, whole_number
from aqr_field.cli.terminal import make_console
from aqr_field.dataset.frames import list_frames, read_frame
from aqr_field.errors import ConfigError, DatasetError
from aqr_field.perception.detector import OnnxDetector
from aqr_field.perception.evaluation import coco_scores
from aqr_field.training.detector_data import input_size_for
from aqr_field.training.extra import require_train_extra

OPERATING_CONF = 0.25
EVAL_CONF = 0.001


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "detector",
        help="train the default scout detector (ONNX) or score a detector on a dataset",
        description="The scout's ONNX detector: train the project's own, or score any "
        "model in the Ultralytics [1, 4 + nc, N] layout (a user's YOLO export too).",
    )
    sub = parser.add_subparsers(dest="detector_command", metavar="ACTION", required=True)

    train = sub.add_parser(
        "train",
        help="train a compact CenterNet on YOLO datasets and export it to ONNX",
        description="Train on the train splits of DATASET..., keep the epoch with the best "
        "val mAP@0.5, export ONNX (Ultralytics layout, names in the metadata) and score it.",
    )
    train.add_argument("datasets", nargs="+", metavar="DATASET", help="YOLO dataset folders")
    train.add_argument("--out", required=True, metavar="MODEL.onnx", help="model to write")
    train.add_argument("--epochs", type=whole_number(1), default=30, help="default 30")
    train.add_argument("--imgsz", type=whole_number(64, 2048), default=640, metavar="W",
                       help="input width, px; height follows 16:9 to a multiple of 16 "
                       "(default 640 -> 640x368)")
    train.add_argument("--seed", type=int, default=0, help="default 0")
    train.add_argument("--batch", type=whole_number(1), default=16, help="crops per step")
    train.add_argument("--threads", type=whole_number(1), default=1,
                       help="torch threads (default 1: a shared machine)")
    train.add_argument("--init", metavar="MODEL.onnx",
                       help="start from this model's weights (the shipped policies/"
                       "detector.onnx or another CenterNetTiny export): fine-tuning")
    train.add_argument("--steps", type=whole_number(1), metavar="N",
                       help="optimizer steps in all (overrides --epochs; equal budgets)")
    train.add_argument("--warmup-frac", type=number_between(0.0, 0.5), default=0.05,
                       metavar="F", help="warm-up share of the run's steps (default 0.05)")
    train.add_argument("--lr", type=number_between(1e-6, 1.0), default=3e-3,
                       help="peak learning rate (default 3e-3)")
    train.add_argument("--patience", type=whole_number(0), default=5, metavar="E",
                       help="stop after E epochs without a better val mAP@0.5 "
                       "(default 5; 0: never)")
    train.add_argument("--no-augment", action="store_true",
                       help="crops and flips only (no scale, colour or rotation jitter)")
    train.add_argument("--run-dir", metavar="DIR",
                       help="run folder (default runs/detector/<UTC time>)")
    train.add_argument("--force", action="store_true", help="overwrite an existing --out")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    train.set_defaults(func=run_train)

    ev = sub.add_parser(
        "eval",
        help="COCO mAP@0.5, mAP@0.5:0.95 per class, precision and recall at --conf",
        description="Score MODEL on DATASET's split with pycocotools: AP per class and "
        "overall, precision and recall at the operating threshold (IoU 0.5).",
    )
    ev.add_argument("model", metavar="MODEL", help="ONNX detector")
    ev.add_argument("dataset", metavar="DATASET", help="YOLO dataset folder")
    ev.add_argument("--split", default="val", choices=["train", "val"], help="default val")
    ev.add_argument("--conf", type=number_between(0.001, 0.999), default=OPERATING_CONF,
                    help=f"operating threshold for precision and recall (default {OPERATING_CONF})")
    ev.add_argument("--iou", type=number_between(0.01, 0.99), default=0.5,
                    help="NMS IoU (default 0.5)")
    ev.add_argument("--json", action="store_true", help="print the scores as JSON")
    ev.set_defaults(func=run_eval)


def evaluate_model(model, dataset, split: str = "val", conf: float = OPERATING_CONF,
                   iou: float = 0.5, detector: OnnxDetector | None = None) -> dict:
    """COCO scores of an ONNX model on a dataset split (boxes ranked down to 0.001)."""
    frames = list_frames([dataset], split)
    if not frames:
        raise DatasetError(f"{dataset}: no images in split {split!r}")
    detector = detector or OnnxDetector(model, conf=EVAL_CONF, iou=iou)
    truths, dets = [], []
    t0 = time.perf_counter()
    for frame in frames:
        image, truth = read_frame(frame)
        truths.append(truth)
        dets.append(detector.detect(image))
    seconds = time.perf_counter() - t0
    scores = coco_scores(truths, dets, conf)
    scores.update(model=str(model), dataset=str(dataset), split=split,
                  input_size=list(detector.input_size),
                  ms_per_frame=round(1000 * seconds / len(frames), 2))
    return scores


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def print_scores(scores: dict, console: Console | None = None) -> None:
    console = console or make_console()
    table = Table(title=f"{scores['model']} on {scores['dataset']} ({scores['split']}, "
                        f"{scores['frames']} frames, precision/recall at conf {scores['conf']})")
    for col in ("class", "labels", "mAP@0.5", "mAP@0.5:0.95", "precision", "recall"):
        table.add_column(col, justify="left" if col == "class" else "right")
    rows = [*scores["classes"].items(), ("diseased + dead", scores["positives"]),
            ("[bold]all[/]", scores["overall"])]
    for name, r in rows:
        table.add_row(name, str(r["labels"]), _fmt(r["ap50"]), _fmt(r["ap50_95"]),
                      _fmt(r["precision"]), _fmt(r["recall"]))
    console.print(table)


def run_eval(args: argparse.Namespace) -> int:

    scores = evaluate_model(args.model, args.dataset, args.split, args.conf, args.iou)
    if args.json:
        print(json.dumps(scores, indent=2))
    else:
        print_scores(scores)
    return 0


def command_line(args: argparse.Namespace) -> str:
    """The ``aqr-fly detector train ...`` line that reproduces this run."""
    words = ["aqr-fly", "detector", "train", *args.datasets]
    for flag in ("out", "epochs", "steps", "imgsz", "seed", "batch", "lr", "warmup_frac",
                 "patience", "init", "threads", "run_dir"):
        value = getattr(args, flag, None)
        if value is not None:
            words += [f"--{flag.replace('_', '-')}", str(value)]
    words += [f"--{flag.replace('_', '-')}" for flag in ("no_augment", "force", "quiet")
              if getattr(args, flag, False)]
    return shlex.join(words)


def run_train(args: argparse.Namespace) -> int:
    require_train_extra("aqr-fly detector train", ("torch", "onnx"))
    # torch enters here, not at import: `aqr-fly --help` and flight never load it
    from aqr_field.training.detector_data import Augment
    from aqr_field.training.detector_train import DetectorConfig, export_onnx, train_detector
    from aqr_field.training.plots import plot_detector_curves

    out = Path(args.out)
    if out.exists() and not args.force:
        raise ConfigError(f"--out: {out} exists (use --force to overwrite)")
    if out.suffix != ".onnx":
        raise ConfigError(f"--out: {out} should end in .onnx")
    train_frames = list_frames(args.datasets, "train")
    val_frames = list_frames(args.datasets, "val")
    if not train_frames:
        raise DatasetError(f"{', '.join(args.datasets)}: no images in the train split")
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / "detector" / stamp
    if run_dir.exists() and any(run_dir.iterdir()) and not args.force:
        raise ConfigError(f"--run-dir: {run_dir} exists and is not empty (use --force)")
    (run_dir / "plots").mkdir(parents=True, exist_ok=True)
    if args.init and not Path(args.init).is_file():
        raise ConfigError(f"--init: {args.init} is not a file")
    augment = Augment.none() if args.no_augment else Augment()
    config = DetectorConfig(epochs=args.epochs, imgsz=args.imgsz,
                            input_size=input_size_for(args.imgsz), batch=args.batch,
                            seed=args.seed, threads=args.threads, lr=args.lr,
                            warmup_frac=args.warmup_frac, patience=args.patience,
                            augment=augment, init=args.init, steps=args.steps)
    if args.init:
        _check_init(args.init, config.input_size)
    trained_for = training_envelope(args.datasets, augment)
    write_atomic(run_dir / "command.txt", (command_line(args) + "\n").encode())
    write_atomic(run_dir / "config.json", (json.dumps(
        {**dataclasses.asdict(config), "datasets": args.datasets,
         "train_frames": len(train_frames), "val_frames": len(val_frames)}, indent=2) + "\n"
    ).encode())

    records = []
    steps = config.total_steps(len(train_frames))
    bar = Progress(TextColumn("[bold]detector"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("loss {task.fields[loss]:.3f}  val mAP50 {task.fields[map]:.3f}"),
                   TimeRemainingColumn(), console=make_console(stderr=True), disable=args.quiet)
    task = bar.add_task("train", total=steps, loss=0.0, map=0.0)

    def on_epoch(record) -> None:
        records.append(record)
        _write_csv(run_dir / "epochs.csv", records)
        plot_detector_curves(records, run_dir / "plots" / "detector_curves.png")
        bar.update(task, map=record.val_map50)

    with bar:
        result = train_detector(
            train_frames, val_frames, config,
            on_step=lambda step, loss: bar.update(task, completed=step, loss=loss),
            on_epoch=on_epoch,
        )
    params = sum(p.numel() for p in result.net.parameters())
    model = export_onnx(result.net, config.input_size, {
        "description": "aqr-field CenterNetTiny scout detector (Zhou et al. 2019)",
        "params": params, "best_epoch": result.best_epoch, "epochs": len(result.records),
        "steps": result.steps, "command": command_line(args),
        **{k: json.dumps(v) for k, v in trained_for.items()},
    })
    write_atomic(out, model)
    metrics = {"params": params, "best_epoch": result.best_epoch,
               "interrupted": result.interrupted, "stopped_early": result.stopped_early,
               "steps": result.steps, "trained_for": trained_for, "model_bytes": len(model),
               "seconds": round(sum(r.seconds for r in result.records), 1)}
    if val_frames:
        metrics["val"] = {}
        for dataset in args.datasets:
            if list_frames([dataset], "val"):
                metrics["val"][dataset] = evaluate_model(out, dataset)
    write_atomic(run_dir / "metrics.json", (json.dumps(metrics, indent=2) + "\n").encode())
    console = make_console()
    console.print(f"wrote {out} ({len(model) / 1024:.0f} KiB, {params:,} parameters, best "
                  f"epoch {result.best_epoch} of {len(result.records)}); run folder {run_dir}")
    for scores in metrics.get("val", {}).values():
        print_scores(scores, console)
    return 130 if result.interrupted else 0


def _check_init(model: str, input_size: tuple[int, int]) -> None:
    """--init must be a readable detector of this input size (one line, exit 2, if not)."""
    detector = OnnxDetector(model)
    if tuple(detector.input_size) != tuple(input_size):
        raise ConfigError(f"--init: {model} takes {detector.input_size[0]}x"
                          f"{detector.input_size[1]} input, this run {input_size[0]}x"
                          f"{input_size[1]} (set --imgsz to match)")


def training_envelope(datasets, augment) -> dict:
    """What the model is trained for, from the datasets' ``generate.json`` (rendered sets):
    the scout altitudes and ground sample distance (nadir, m per frame pixel) of their
    frames, and the scale augmentation on top; empty when a set's altitude is unknown
    (photos)."""
    altitudes, gsd = [], []
    for dataset in map(Path, datasets):
        spec = dataset / "generate.json"
        if not spec.is_file():
            return {}
        g = json.loads(spec.read_text(encoding="utf-8"))
        lo = g.get("altitude_min_m", g["altitude_m"] * (1 - g.get("altitude_jitter", 0.1)))
        hi = g.get("altitude_max_m", g["altitude_m"] * (1 + g.get("altitude_jitter", 0.1)))
        metres_per_px = 2 * math.tan(math.radians(g["hfov_deg"]) / 2) / g["image"][0]
        altitudes += [lo, hi]
        gsd += [lo * metres_per_px, hi * metres_per_px]
    if not altitudes:
        return {}
    return {"altitudes_m": [round(min(altitudes), 2), round(max(altitudes), 2)],
            "gsd_m_per_px": [round(min(gsd), 5), round(max(gsd), 5)],
            "scale_augment": list(augment.scale)}


def _write_csv(path: Path, records) -> None:
    buffer = io.StringIO()
    names = [f.name for f in dataclasses.fields(records[0])]
    writer = csv.DictWriter(buffer, fieldnames=names)
    writer.writeheader()
    for r in records:
        writer.writerow({k: round(v, 6) if isinstance(v, float) else v
                         for k, v in dataclasses.asdict(r).items()})
    write_atomic(path, buffer.getvalue().encode())
