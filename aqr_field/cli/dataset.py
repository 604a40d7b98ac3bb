"""`aqr-fly dataset check|curate|stats|preview|generate`: look after the YOLO datasets."""

from __future__ import annotations

import argparse
import json
import sys

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from aqr_field.cli import dataset_attach, dataset_labels
from aqr_field.cli.argtypes import number_between, whole_number
from aqr_field.cli.terminal import make_console
from aqr_field.dataset.check import check_dataset
from aqr_field.dataset.curate import curate
from aqr_field.dataset.layout import read_data_yaml
from aqr_field.dataset.preview import write_contact_sheet
from aqr_field.dataset.scout_frames import SCOUT_MIN_AREA_FRAC, generate_scout_frames
from aqr_field.dataset.stats import dataset_stats
from aqr_field.errors import DatasetError

MAX_PRINTED_PROBLEMS = 50  # the first problems and a count: a broken folder is not a flood


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "dataset",
        help="check, curate (Table III splits), summarise or preview a YOLO dataset",
        description="Work with the YOLO datasets that missions and training write.",
    )
    sub = parser.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)

    check = sub.add_parser(
        "check",
        help="verify layout, labels, images and index (exit 2 on any problem)",
        description="One line per problem; exit status 2 if there is any.",
    )
    check.add_argument("dir", metavar="DIR", help="dataset folder (holds data.yaml)")
    check.set_defaults(func=run_check)

    curate = sub.add_parser(
        "curate",
        help="write a curated copy: AQR quartile q1..q4, full, or random (Table III)",
        description=(
            "Curate the training split by AQR (the paper's Table III). The pool is the "
            "training frames with an image and AQR > 0; q1..q4 are its AQR quarters, "
            "full is all of it, random a seeded sample as large as q4. The val split is "
            "copied whole, so every curated set is measured on the same frames."
        ),
    )
    curate.add_argument("dir", metavar="DIR", help="source dataset folder")
    curate.add_argument(
        "--split", required=True, help="q1, q2, q3, q4, full or random (q4 = best AQR)"
    )
    curate.add_argument("--out", required=True, metavar="DIR2", help="new folder (must not exist)")
    curate.add_argument("--seed", type=int, default=0, help="seed of the random split (default 0)")
    curate.set_defaults(func=run_curate)

    stats = sub.add_parser("stats", help="frames per source and split, boxes per class, AQR")
    stats.add_argument("dir", metavar="DIR", help="dataset folder")
    stats.add_argument("--json", action="store_true", help="print the numbers as JSON")
    stats.set_defaults(func=run_stats)

    preview = sub.add_parser("preview", help="contact sheet of frames with boxes and AQR")
    preview.add_argument("dir", metavar="DIR", help="dataset folder")
    preview.add_argument("--out", required=True, help="PNG to write")
    preview.add_argument("-n", type=int, default=24, help="frames on the sheet (default 24)")
    preview.add_argument("--cols", type=int, default=6, help="thumbnails per row (default 6)")
    preview.add_argument(
        "--order",
        default="spread",
        choices=["spread", "positives", "best", "index"],
        help="spread: evenly over AQR (default); positives: spread over frames with a "
        "diseased or dead plant; best: highest AQR; index: first written",
    )
    preview.set_defaults(func=run_preview)

    generate = sub.add_parser(
        "generate",
        help="render scout-altitude frames of fresh simulated plantations (detector training)",
        description="Render labelled scout frames of N fresh plantations into a new YOLO "
        "dataset, split by field (no field in both train and val). Labels keep boxes down "
        f"to {SCOUT_MIN_AREA_FRAC:.1%} of the frame (a dead plant at 15 m is ~0.5 %).",
    )
    generate.add_argument("--fields", type=whole_number(1), required=True, metavar="N",
                          help="plantations to draw")
    generate.add_argument("--altitude", type=number_between(2.0, 120.0), default=15.0,
                          metavar="M", help="scout altitude above ground, m (default 15; "
                          "+-10 %% unless --altitude-max)")
    generate.add_argument("--altitude-max", type=number_between(2.0, 120.0), metavar="M",
                          help="draw each frame's altitude uniformly in [--altitude, M]")
    generate.add_argument("--look", choices=["random", "sim"], default="random",
                          help="random: every field its own ground, plants, colour profile "
                          "and optics (default); sim: the simulator's own field")
    generate.add_argument("--out", required=True, metavar="DIR", help="new dataset folder")
    generate.add_argument("--seed", type=int, default=0,
                          help="field i is plantation (seed, i) (default 0)")
    generate.add_argument("--imgsz", type=whole_number(64, 4096), default=640, metavar="W",
                          help="frame width, px; height is 9/16 of it (default 640 -> 640x360)")
    generate.add_argument("--frames-per-field", type=whole_number(1), default=30, metavar="K",
                          help="frames per plantation (default 30)")
    generate.add_argument("--pitch", type=number_between(-90.0, 0.0), default=-90.0,
                          metavar="DEG", help="gimbal pitch, deg (default -90, nadir)")
    generate.add_argument("--val-frac", type=number_between(0.0, 0.9), default=0.2,
                          help="share of the fields held out for val (default 0.2)")
    generate.add_argument("--quiet", action="store_true", help="no progress bar")
    generate.set_defaults(func=run_generate)
    dataset_labels.register(sub)  # import, export
    dataset_attach.register(sub)


def run_check(args: argparse.Namespace) -> int:

    problems, summary = check_dataset(args.dir)
    for line in problems[:MAX_PRINTED_PROBLEMS]:
        print(f"{args.dir}: {line}", file=sys.stderr)
    if len(problems) > MAX_PRINTED_PROBLEMS:
        print(f"... and {len(problems) - MAX_PRINTED_PROBLEMS} more", file=sys.stderr)
    if problems:
        print(f"{len(problems)} problem(s) in {args.dir}", file=sys.stderr)
        return 2
    images = summary["images"]
    print(
        f"ok: {args.dir}: {summary['frames']} frames, {images['train']} train + "
        f"{images['val']} val images, {summary['index_only']} index-only, "
        f"{summary['boxes']} boxes"
    )
    return 0


def run_curate(args: argparse.Namespace) -> int:

    s = curate(args.dir, args.out, args.split, seed=args.seed)
    print(
        f"wrote {args.out}: split {s['split']}, {s['train_frames']} train frames "
        f"(AQR mean {s['aqr_mean']:.3f}, {s['aqr_min']:.3f}..{s['aqr_max']:.3f}), "
        f"{s['val_frames']} val frames"
    )
    return 0


def run_stats(args: argparse.Namespace) -> int:

    read_data_yaml(args.dir)  # a clear error when DIR is not a dataset
    s = dataset_stats(args.dir)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0

    console = make_console()
    console.print(
        f"[bold]{args.dir}[/]: {s['frames']} frames ({s['with_image']} with images, "
        f"{s['index_only']} index-only, {s['projected']} with projected labels); "
        f"train {s['frames_by_split']['train']}, val {s['frames_by_split']['val']}"
    )
    table = Table(title="frames and boxes by source")
    table.add_column("source")
    table.add_column("frames", justify="right")
    for name in s["boxes_by_class"]:
        table.add_column(f"{name} boxes", justify="right")
    for source, n in s["frames_by_source"].items():
        per = s["boxes_by_source"].get(source, {})
        table.add_row(source, str(n), *(str(per.get(c, 0)) for c in s["boxes_by_class"]))
    table.add_row("[bold]all[/]", str(s["frames"]), *(str(v) for v in s["boxes_by_class"].values()))
    console.print(table)
    mean_all = "-" if s["aqr_mean_all"] is None else f"{s['aqr_mean_all']:.3f}"
    mean_pos = "-" if s["aqr_mean_positive"] is None else f"{s['aqr_mean_positive']:.3f}"
    console.print(
        f"AQR mean {mean_all} over all frames, {mean_pos} over the "
        f"{s['frames'] - s['no_positive']} frames with a positive; "
        f"{s['no_positive']} frames with no positive (AQR 0)"
    )
    hist = Table(title="AQR histogram (frames with a positive)", show_edge=False)
    hist.add_column("AQR")
    hist.add_column("frames", justify="right")
    hist.add_column("")
    peak = max(s["aqr_hist"] + [1])
    edges = s["aqr_bin_edges"]
    for k, n in enumerate(s["aqr_hist"]):
        bar = "█" * int(round(40 * n / peak))
        hist.add_row(f"{edges[k]:.2f}-{edges[k + 1]:.2f}", str(n), f"[green]{bar}[/]")
    console.print(hist)
    return 0


def run_preview(args: argparse.Namespace) -> int:

    if args.n < 1 or args.cols < 1:
        raise DatasetError("-n and --cols must be at least 1")
    read_data_yaml(args.dir)  # a clear error when DIR is not a dataset
    out = write_contact_sheet(args.dir, args.out, n=args.n, cols=args.cols, order=args.order)
    print(f"wrote {out}")
    return 0


def run_generate(args: argparse.Namespace) -> int:

    total = args.fields * args.frames_per_field
    bar = Progress(TextColumn("[bold]generate"), BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), console=make_console(stderr=True), disable=args.quiet)
    task = bar.add_task("generate", total=total)
    with bar:
        s = generate_scout_frames(
            args.out, args.fields, altitude_m=args.altitude, altitude_max_m=args.altitude_max,
            look=args.look, frames_per_field=args.frames_per_field,
            seed=args.seed, width_px=args.imgsz, height_px=round(args.imgsz * 9 / 16),
            pitch_deg=args.pitch, val_frac=args.val_frac,
            on_frame=lambda n: bar.update(task, completed=n),
        )
    boxes = {split: sum(v.values()) for split, v in s["boxes"].items()}
    print(
        f"wrote {args.out}: {s['frames']['train']} train frames ({boxes['train']} boxes) from "
        f"{args.fields - len(s['val_fields'])} fields, {s['frames']['val']} val frames "
        f"({boxes['val']} boxes) from {len(s['val_fields'])} fields"
    )
    return 0
