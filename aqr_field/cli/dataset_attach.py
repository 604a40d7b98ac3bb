"""`aqr-fly dataset attach RUN_DIR PHOTOS_DIR`: the camera's own photos into a run's dataset."""

from __future__ import annotations

import argparse

from aqr_field.cli.argtypes import number_between
from aqr_field.dataset.attach import TOLERANCE_S, attach_photos

MAX_LISTED = 20  # unmatched files named one a line, then a count


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``attach`` to the ``dataset`` actions."""
    p = sub.add_parser(
        "attach",
        help="match the camera's own photos (SD card) to the run's frames by EXIF time "
             "and GPS and put them into its dataset",
        description="Pair each photo's EXIF time (and GPS, when it has one) with the "
                    "capture and orbit frames that hold no image, under one camera clock "
                    "offset estimated from the pairs; copy each matched photo to its "
                    "frame's image, label it from the frame's boxes, and list what did "
                    "not match on either side.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="a flight's run folder")
    p.add_argument("photos_dir", metavar="PHOTOS_DIR", help="folder of the camera's JPEGs "
                   "(searched with its subfolders, e.g. the card's DCIM)")
    p.add_argument("--tolerance", type=number_between(0.05, 30.0), default=TOLERANCE_S,
                   metavar="S", help="largest time residual of a pair, seconds "
                   "(default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    result = attach_photos(args.run_dir, args.photos_dir, args.tolerance)
    offset = "-" if result.offset_s is None else f"{result.offset_s:+.2f} s"
    print(f"attached {len(result.pairs)} photos to frames; camera clock offset {offset} "
          f"(camera minus flight); {len(result.unmatched_photos)} photos and "
          f"{len(result.unmatched_frames)} frames unmatched")
    for photo in result.unmatched_photos[:MAX_LISTED]:
        why = "no EXIF time" if photo.time_s is None else "no frame at its time and place"
        print(f"  photo not matched: {photo.path} ({why})")
    for frame_id in result.unmatched_frames[:MAX_LISTED]:
        print(f"  frame not matched: {frame_id}")
    hidden = (max(0, len(result.unmatched_photos) - MAX_LISTED)
              + max(0, len(result.unmatched_frames) - MAX_LISTED))
    if hidden:
        print(f"  ... and {hidden} more")
    return 0
