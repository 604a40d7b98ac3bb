"""`aqr-fly export RUN_DIR --format csv|kml|gpkg|geojson`: the sick-plant list for the crew."""

from __future__ import annotations

import argparse
from pathlib import Path

from aqr_field.errors import AqrError
from aqr_field.export.formats import FORMATS, write_export
from aqr_field.export.plant_list import plant_list

DEFAULT_NAME = "sick-plants"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="write the run's sick plants (row, plant, lat/lon, photos) as CSV, KML, "
             "GeoPackage or GeoJSON",
        description="One row per diseased or dead plant the run mapped: its id (the name "
                    "its frames carry, kept across --resume), row and plant number along "
                    "the row, lat/lon, class, confidence and the frames that show it, best "
                    "AQR first. KML opens in Google Earth, GeoPackage and GeoJSON in QGIS, "
                    "CSV in a spreadsheet.",
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a flight's run folder")
    parser.add_argument("--format", choices=list(FORMATS), default="csv",
                        help="file format (default: %(default)s)")
    parser.add_argument("--out", metavar="FILE",
                        help=f"output file (default: RUN_DIR/{DEFAULT_NAME}.<format>)")
    parser.add_argument("--force", action="store_true", help="replace an existing output file")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(args.run_dir) / (
        DEFAULT_NAME + FORMATS[args.format])
    if out.exists() and not args.force:
        raise AqrError(f"--out: {out} exists (use --force to replace it)")
    if not out.parent.is_dir():
        raise AqrError(f"--out: folder {out.parent} does not exist")
    plants = plant_list(args.run_dir)
    write_export(plants, args.format, out)
    kinds = {c: sum(p.class_name == c for p in plants.plants) for c in ("diseased", "dead")}
    print(f"wrote {out}: {len(plants.plants)} sick plants ({kinds['diseased']} diseased, "
          f"{kinds['dead']} dead)")
    return 0
