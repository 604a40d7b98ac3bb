"""`aqr-fly package` (bundle a trained policy into a verified package) and `aqr-fly keygen`."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from aqr_field.errors import ConfigError
from aqr_field.policy import signing
from aqr_field.policy.package import RUN_MISSION, build_package


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "package",
        help="bundle a trained Q-table + capture network into a verified .aqrpkg",
        description=(
            "Bundle a scout Q-table and capture network into one checksummed (optionally "
            "signed) policy package; flying loads only packages. Give --from-run RUN, or "
            "--qtable and --capture."
        ),
    )
    src = p.add_argument_group("inputs (either --from-run, or --qtable and --capture)")
    src.add_argument("--from-run", metavar="RUN", help="an `aqr-fly train` run folder")
    src.add_argument("--qtable", metavar="Q.json", help="scout Q-table JSON")
    src.add_argument("--capture", metavar="WEIGHTS", help="capture network weights (.npz)")
    p.add_argument("--out", required=True, metavar="PKG", help="package to write (NAME.aqrpkg)")
    p.add_argument("--field", metavar="MISSION.yaml",
                   help="record the field this policy is for (default: the mission the run "
                        "was trained for, train --mission)")
    p.add_argument("--sign", metavar="KEY", help="Ed25519 private key (aqr-fly keygen) to sign")
    p.add_argument(
        "--epsilon",
        type=float,
        metavar="EPS",
        help="deployment epsilon of the capture network (default: the run's capture_eps_end, "
        "else 0.05)",
    )
    p.add_argument(
        "--detector",
        metavar="MODEL.onnx",
        help="the scout's ONNX detector to ship (aqr-fly detector train, or your own "
        "Ultralytics export)",
    )
    p.add_argument(
        "--detector-eval",
        metavar="EVAL.json",
        help="`aqr-fly detector eval MODEL DATASET --json` output: its figures go into the "
        "manifest",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing --out")
    p.set_defaults(func=run)

    k = subparsers.add_parser(
        "keygen",
        help="create an Ed25519 key pair for signing packages",
        description="Write a private key (mode 0600) to KEY and its public key to KEY.pub.",
    )
    k.add_argument("--out", required=True, metavar="KEY", help="private key file to create")
    k.set_defaults(func=run_keygen)


def _command(args: argparse.Namespace) -> str:
    """The canonical command line of this invocation, recorded in the manifest."""
    argv = ["aqr-fly", "package"]
    for flag in ("from_run", "qtable", "capture", "field", "sign", "epsilon", "detector",
                 "detector_eval", "out"):
        value = getattr(args, flag)
        if value is not None:
            argv += [f"--{flag.replace('_', '-')}", str(value)]
    if args.force:
        argv.append("--force")
    return shlex.join(argv)


def _trained_mission(run_dir: Path | None) -> Path | None:
    """The mission a run was trained for (``train --mission``), which the package then
    records as its field; a package without one warns on no other field."""
    path = None if run_dir is None else run_dir / RUN_MISSION
    return path if path is not None and path.is_file() else None


def run(args: argparse.Namespace) -> int:


    if args.from_run:
        if args.qtable or args.capture:
            raise ConfigError("--from-run takes the Q-table and weights from the run; "
                              "do not also give --qtable/--capture")
        run_dir = Path(args.from_run)
        qtable, capture = run_dir / "qtable.json", run_dir / "capture.npz"
        for path in (qtable, capture):
            if not path.is_file():
                raise ConfigError(f"--from-run {run_dir}: {path.name} is missing")
    elif args.qtable and args.capture:
        qtable, capture = Path(args.qtable), Path(args.capture)
        run_dir = _run_folder_of(qtable, capture)
    else:
        raise ConfigError("give --from-run RUN, or both --qtable Q.json and --capture WEIGHTS")

    package = build_package(
        qtable,
        capture,
        args.out,
        field_mission=args.field or _trained_mission(run_dir),
        sign_key=args.sign,
        run_dir=run_dir,
        deployment_epsilon=args.epsilon,
        package_command=_command(args),
        overwrite=args.force,
        detector_path=args.detector,
        detector_eval=args.detector_eval,
    )
    metrics = package.manifest["training"].get("final_metrics")
    if isinstance(metrics, dict) and metrics.get("interrupted"):
        print(f"note: the training run was interrupted after {metrics.get('episodes')} episodes; "
              "the package holds the policy as it was then")
    size = sum(package.members.values())
    signed = f"signed by {package.signer[:16]}..." if package.signer else "unsigned"
    print(f"wrote {args.out} ({len(package.members)} members, {size} bytes unpacked, {signed})")
    print(f"inspect it with: aqr-fly inspect {shlex.quote(str(args.out))}")
    return 0


def _run_folder_of(qtable, capture):
    """The training run both files come from, if they sit together in one."""
    folder = qtable.parent
    if capture.parent == folder and (folder / "config.json").is_file():
        return folder
    return None


def run_keygen(args: argparse.Namespace) -> int:

    private, public = signing.generate_keypair(args.out)
    key = signing.load_public_key(public)
    print(f"wrote private key {private} (mode 0600; keep it off the drone)")
    print(f"wrote public key  {public} (fingerprint sha256:{signing.fingerprint(key)})")
    return 0
