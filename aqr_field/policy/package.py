"""Policy packages: the one artifact a drone flies, built from a training run and verified.

A package (``NAME.aqrpkg``) is a zip archive holding exactly

- ``manifest.json``: format name and version, creation time, tool version, the training
  command, config and final metrics, the field it was trained for (if any), the capture
  network's architecture, input normalisation and deployment epsilon, and the SHA-256
  and size of every other member;
- ``qtable.json``: the scout's Q-table document (``aqr_field.policy.qtable``);
- ``capture.npz``: the capture network's float32 weights (``aqr_field.policy.capture_net``);
- ``detector.onnx`` (optional): the scout's ONNX detector (``aqr_field.perception.detector``),
  with its input size, classes and evaluation figures in the manifest;
- ``manifest.sig`` (optional): an Ed25519 signature over the exact bytes of
  ``manifest.json``, which pins everything else by hash.

``load_package`` reads the archive into memory (never onto disk), bounds every size
before decompressing, and refuses anything it did not write itself, with one line
naming the member and the problem. No torch anywhere on this path.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import math
import os
import platform
import shlex
import sys
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aqr_field import __version__
from aqr_field.atomic_io import write_atomic
from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import AqrError, PackageError, PolicyError
from aqr_field.mission import load_mission
from aqr_field.policy import signing
from aqr_field.policy.archive import read_limited, read_members
from aqr_field.policy.capture_net import CaptureNet, state_features
from aqr_field.policy.qtable import ScoutQTable

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "PACKAGE_SUFFIX",
    "DEFAULT_DEPLOYMENT_EPSILON",
    "PolicyPackage",
    "RUN_MISSION",
    "build_package",
    "load_package",
    "load_package_bytes",
]

FORMAT_NAME = "aqr-field/policy-package"
FORMAT_VERSION = 1
PACKAGE_SUFFIX = ".aqrpkg"
# a training run's copy of the mission it trained for (``aqr-fly train --mission``): the
# field its package is recorded for unless ``--field`` names another
RUN_MISSION = "mission.yaml"
MANIFEST, QTABLE, CAPTURE, SIGNATURE = "manifest.json", "qtable.json", "capture.npz", "manifest.sig"
DETECTOR = "detector.onnx"
PAYLOAD_MEMBERS = (QTABLE, CAPTURE)  # every package; the detector is optional
# Exploration the capture drone keeps at flight time when the run does not say: small
# enough to follow the network, large enough not to dither forever between two cells.
DEFAULT_DEPLOYMENT_EPSILON = 0.05

# A package without a detector is ~10 KB; the project's detector is under 1 MB, a user's
# Ultralytics export (YOLOv8n/YOLO11n) about 10 MB. Checked before anything is decompressed.
MAX_PACKAGE_BYTES = 80 * 1024 * 1024
MAX_MEMBER_BYTES = 1024 * 1024
MAX_DETECTOR_BYTES = 64 * 1024 * 1024
MAX_TOTAL_BYTES = MAX_DETECTOR_BYTES + 4 * 1024 * 1024
_MAX_RUN_FILE_BYTES = 1024 * 1024
_MAX_LIST_IN_MANIFEST = 64  # longer lists in config / metrics are summarised, not copied
_PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".joblib", ".ckpt")


# -- manifest schema (what verification relies on; informational parts pass through) -----

_Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class _Member(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sha256: _Sha256
    size: int = Field(ge=0, le=MAX_DETECTOR_BYTES)


class _Grid(BaseModel):
    cols: int = Field(gt=0)
    rows: int = Field(gt=0)


class _Scout(BaseModel):
    member: Literal["qtable.json"]
    grid: _Grid


class _Architecture(BaseModel):
    layers: list[int]


class _Capture(BaseModel):
    member: Literal["capture.npz"]
    architecture: _Architecture
    deployment_epsilon: float = Field(ge=0.0, le=1.0, allow_inf_nan=False)


class _Detector(BaseModel):
    member: Literal["detector.onnx"]
    input_size: list[int] = Field(min_length=2, max_length=2)
    classes: list[str]


class _Signature(BaseModel):
    model_config = ConfigDict(extra="forbid")
    algorithm: Literal["ed25519"]
    public_key_sha256: _Sha256
    member: Literal["manifest.sig"]


class _Manifest(BaseModel):
    format: Literal["aqr-field/policy-package"]
    format_version: Literal[1]
    created_utc: str
    members: dict[str, _Member]
    scout: _Scout
    capture: _Capture
    detector: _Detector | None = None
    signature: _Signature | None = None


# -- the loaded package ---------------------------------------------------------------


@dataclass(frozen=True)
class PolicyPackage:
    """A verified package: the scout table, the capture network and the manifest.

    ``signature`` is ``"verified"`` (checked against the given public key),
    ``"unverified"`` (signed, but no key was given) or ``"unsigned"``. ``detector`` is
    the ONNX model's bytes (hash-checked like every member), or None.
    """

    qtable: ScoutQTable
    capture: CaptureNet
    manifest: dict
    source: str = ""
    signature: str = "unsigned"
    members: dict[str, int] = field(default_factory=dict)
    detector: bytes | None = None

    @property
    def signer(self) -> str | None:
        """SHA-256 fingerprint of the signing key named in the manifest, if signed."""
        sig = self.manifest.get("signature")
        return sig["public_key_sha256"] if sig else None

    def grid_problem(self, mission: Any) -> str | None:
        """Why the Q-table cannot fly ``mission``'s grid (one line), or None when it fits."""
        q, grid = self.qtable, mission.grid
        if (q.cols, q.rows) == (grid.cols, grid.rows):
            return None
        where = mission.source.name if mission.source is not None else "MISSION.yaml"
        return (
            f"policy: the Q-table is {q.cols}x{q.rows} ({Path(self.source).name}), the mission "
            f"grid {grid.cols}x{grid.rows}: train a table for this grid (aqr-fly train --mission "
            f"{where} --out runs/NAME, then aqr-fly package --from-run runs/NAME --detector "
            "MODEL.onnx --out NAME.aqrpkg)"
        )

    def other_field_warning(self, mission: Any) -> str | None:
        """A line for the operator when the table was trained for another field.

        Its values then describe that field's disease pattern, not this one's: the default
        value-coverage route still visits every cell, only the order is uninformed.
        """
        trained = (self.manifest.get("field") or {}).get("field")
        if trained is None:
            return None
        here = _plain(mission.field.model_dump(mode="json", exclude_none=True))
        # keys newer than the package (planting, ground control) count only when set
        fields = type(mission.field).model_fields
        here = {k: v for k, v in here.items() if k in trained or k not in fields
                or getattr(mission.field, k) != fields[k].default}
        if trained == here:
            return None
        name = self.manifest["field"].get("mission", "another mission")
        return (
            f"policy: {Path(self.source).name} was trained for the field of mission {name!r}, "
            "not this one: the route still covers every cell, in that field's order of value "
            "(aqr-fly train --mission for a table of this field)"
        )


def load_package(
    path: str | os.PathLike,
    public_key: str | os.PathLike | bytes | Ed25519PublicKey | None = None,
    require_signature: bool = False,
) -> PolicyPackage:
    """Read and verify a package file; any problem raises ``PackageError`` (one line).

    With ``public_key`` the package must carry a valid signature by that key;
    ``require_signature`` without a key is itself an error (there is nothing to check
    the signature against).
    """
    p = Path(path)
    try:
        data = read_bounded(p, MAX_PACKAGE_BYTES)
    except IsADirectoryError:
        raise PackageError(f"{p}: is a folder, expected a {PACKAGE_SUFFIX} file") from None
    except FileRefused as err:
        raise PackageError(f"{p}: {err}; refusing to read it as a policy package") from None
    except OSError as err:
        raise PackageError(f"{p}: cannot read policy package ({err.strerror or err})") from None
    return load_package_bytes(data, str(p), public_key, require_signature)


def load_package_bytes(
    data: bytes,
    label: str = "package",
    public_key: str | os.PathLike | bytes | Ed25519PublicKey | None = None,
    require_signature: bool = False,
) -> PolicyPackage:
    """Verify a package held in memory (see ``load_package``)."""
    if len(data) > MAX_PACKAGE_BYTES:
        raise PackageError(f"{label}: over the {MAX_PACKAGE_BYTES}-byte package limit; refusing")
    key = signing.load_public_key(public_key) if public_key is not None else None
    if require_signature and key is None:
        raise PackageError(f"{label}: a signature is required but no public key was given")
    members = read_members(
        data,
        label=label,
        error=PackageError,
        max_members=8,
        max_member_bytes=MAX_DETECTOR_BYTES,
        max_total_bytes=MAX_TOTAL_BYTES,
    )
    _refuse_pickles(members, label)
    for name, raw in members.items():
        if name != DETECTOR and len(raw) > MAX_MEMBER_BYTES:
            raise PackageError(
                f"{label}: member {name!r} unpacks to {len(raw)} bytes, over the "
                f"{MAX_MEMBER_BYTES}-byte limit; refusing"
            )
    allowed = (MANIFEST, *PAYLOAD_MEMBERS, DETECTOR, SIGNATURE)
    for name in members:
        if name not in allowed:
            raise PackageError(
                f"{label}: unexpected member {name!r} (a package holds only "
                f"{', '.join(allowed)}); refusing"
            )
    for name in (MANIFEST, *PAYLOAD_MEMBERS):
        if name not in members:
            raise PackageError(f"{label}: missing member {name!r}; refusing")

    manifest_bytes = members[MANIFEST]
    manifest_doc, manifest = _parse_manifest(manifest_bytes, label)
    status = _check_signature(manifest, manifest_bytes, members.get(SIGNATURE), key, label)

    listed = set(manifest.members)
    payload = (*PAYLOAD_MEMBERS, DETECTOR) if manifest.detector is not None else PAYLOAD_MEMBERS
    if listed != set(payload):
        raise PackageError(
            f"{label}: {MANIFEST}: members lists {sorted(listed)}; a package pins exactly "
            f"{sorted(payload)}"
        )
    if manifest.detector is None and DETECTOR in members:
        raise PackageError(f"{label}: {DETECTOR} present but the manifest names no detector")
    if manifest.detector is not None and DETECTOR not in members:
        raise PackageError(f"{label}: missing member {DETECTOR!r}; refusing")
    for name in payload:
        want, raw = manifest.members[name], members[name]
        if len(raw) != want.size or hashlib.sha256(raw).hexdigest() != want.sha256:
            raise PackageError(
                f"{label}: checksum mismatch in {name} (changed after packaging); refusing"
            )

    try:
        text = members[QTABLE].decode("utf-8")
        qtable = ScoutQTable.from_json(text, source=f"{label}: {QTABLE}")
        capture = CaptureNet.from_npz_bytes(
            members[CAPTURE],
            epsilon=manifest.capture.deployment_epsilon,
            name=f"{label}: {CAPTURE}",
        )
    except UnicodeDecodeError:
        raise PackageError(f"{label}: {QTABLE} is not UTF-8 text; refusing") from None
    except PolicyError as err:
        raise PackageError(str(err)) from None
    grid = manifest.scout.grid
    if (grid.cols, grid.rows) != (qtable.cols, qtable.rows):
        raise PackageError(
            f"{label}: manifest grid {grid.cols}x{grid.rows} does not match the Q-table's "
            f"{qtable.cols}x{qtable.rows}"
        )
    layers = capture.architecture()["layers"]
    if manifest.capture.architecture.layers != layers:
        raise PackageError(
            f"{label}: manifest capture layers {manifest.capture.architecture.layers} do not "
            f"match the weights' {layers}"
        )
    return PolicyPackage(
        qtable=qtable,
        capture=capture,
        manifest=manifest_doc,
        source=label,
        signature=status,
        members={name: len(raw) for name, raw in members.items()},
        detector=members.get(DETECTOR),
    )


def _refuse_pickles(members: Mapping[str, bytes], label: str) -> None:
    for name, raw in members.items():
        if name.lower().endswith(_PICKLE_SUFFIXES):
            raise PackageError(f"{label}: member {name!r} is a pickle/torch file; refusing")
        # pickle protocol 2+ opens with PROTO (0x80) and the protocol number
        if len(raw) >= 2 and raw[0] == 0x80 and 2 <= raw[1] <= 5:
            raise PackageError(f"{label}: member {name!r} holds pickled data; refusing")


def _parse_manifest(raw: bytes, label: str) -> tuple[dict, _Manifest]:
    """The manifest as parsed JSON and as its validated schema."""
    where = f"{label}: {MANIFEST}"
    try:
        doc = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError, RecursionError) as err:
        raise PackageError(f"{where}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise PackageError(f"{where}: expected a JSON object")
    if doc.get("format") != FORMAT_NAME:
        raise PackageError(f"{where}: format is {doc.get('format')!r}, not {FORMAT_NAME!r}")
    version = doc.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise PackageError(
            f"{where}: unknown format version {version!r} (this aqr-fly {__version__} reads "
            f"version {FORMAT_VERSION})"
        )
    try:
        return doc, _Manifest.model_validate(doc)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(part) for part in first["loc"])
        raise PackageError(f"{where}: {loc}: {first['msg']}") from None


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not allowed")


def _check_signature(
    manifest: _Manifest,
    manifest_bytes: bytes,
    sig: bytes | None,
    key: Ed25519PublicKey | None,
    label: str,
) -> str:
    declared = manifest.signature
    if sig is None and declared is not None:
        raise PackageError(
            f"{label}: manifest says it is signed but {SIGNATURE} is missing; refusing"
        )
    if sig is not None and declared is None:
        raise PackageError(f"{label}: {SIGNATURE} present but the manifest names no signer")
    if key is None:
        return "unverified" if sig is not None else "unsigned"
    if sig is None:
        raise PackageError(f"{label}: package is unsigned but a signature is required")
    wanted = signing.fingerprint(key)
    if declared.public_key_sha256 != wanted:
        raise PackageError(
            f"{label}: signed by key {declared.public_key_sha256[:16]}..., not by the given "
            f"key {wanted[:16]}...; refusing"
        )
    if not signing.verify(manifest_bytes, sig, key):
        raise PackageError(f"{label}: bad signature on {MANIFEST}; refusing")
    return "verified"


# -- building -------------------------------------------------------------------------


def build_package(
    qtable_path: str | os.PathLike,
    capture_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    field_mission: str | os.PathLike | None = None,
    sign_key: str | os.PathLike | None = None,
    run_dir: str | os.PathLike | None = None,
    deployment_epsilon: float | None = None,
    package_command: str | None = None,
    overwrite: bool = False,
    detector_path: str | os.PathLike | None = None,
    detector_eval: str | os.PathLike | None = None,
) -> PolicyPackage:
    """Validate the inputs, write ``out_path`` atomically, and return it verified.

    ``run_dir`` is an ``aqr-fly train`` run folder whose ``command.txt``,
    ``config.json`` and ``metrics.json`` go into the manifest. ``detector_path`` is an
    ONNX detector to ship (it must load), ``detector_eval`` the JSON of
    ``aqr-fly detector eval --json`` for it (its figures go into the manifest).
    Nothing is written unless every input is valid; an existing ``out_path`` is kept
    unless ``overwrite``.
    """
    out = Path(out_path)
    if out.suffix != PACKAGE_SUFFIX:
        raise PackageError(f"--out {out}: a policy package name must end in {PACKAGE_SUFFIX}")
    if out.is_dir():
        raise PackageError(f"--out {out}: is a folder")
    if out.exists() and not overwrite:
        raise PackageError(f"--out {out}: already exists (pass --force to overwrite)")
    private_key = signing.load_private_key(sign_key) if sign_key is not None else None

    qtable_bytes = _read_input(qtable_path, "--qtable")
    try:
        qtable = ScoutQTable.from_json(qtable_bytes.decode("utf-8"), source=str(qtable_path))
    except UnicodeDecodeError:
        raise PolicyError(f"{qtable_path}: not UTF-8 text, expected a Q-table JSON") from None
    capture = CaptureNet.from_npz(capture_path)
    capture_bytes = capture.to_npz_bytes()

    run = _read_run(Path(run_dir)) if run_dir is not None else {}
    field_info = _field_of(field_mission, qtable) if field_mission is not None else None
    if deployment_epsilon is None:
        deployment_epsilon = _run_epsilon(run.get("config"))
    if not (isinstance(deployment_epsilon, (int, float)) and 0.0 <= deployment_epsilon <= 1.0):
        raise PackageError(f"--epsilon: {deployment_epsilon!r} must be a number in [0, 1]")
    capture = replace(capture, epsilon=float(deployment_epsilon))
    payload = {QTABLE: qtable_bytes, CAPTURE: capture_bytes}
    detector_info = None
    if detector_path is not None:
        payload[DETECTOR] = read_limited(
            detector_path, MAX_DETECTOR_BYTES, f"--detector {detector_path}", PackageError
        )
        detector_info = _describe_detector(payload[DETECTOR], detector_path, detector_eval)
    elif detector_eval is not None:
        raise PackageError("--detector-eval: give the --detector it evaluates")

    manifest = _manifest(
        qtable=qtable,
        capture=capture,
        members=payload,
        detector=detector_info,
        run=run,
        field_info=field_info,
        package_command=package_command,
        signer=signing.fingerprint(private_key) if private_key is not None else None,
    )
    try:
        manifest_bytes = (
            json.dumps(manifest, indent=2, sort_keys=True, allow_nan=False) + "\n"
        ).encode("utf-8")
    except (TypeError, ValueError) as err:
        raise PackageError(f"manifest: not plain JSON ({err})") from None
    entries = [(MANIFEST, manifest_bytes)]
    if private_key is not None:
        entries.append((SIGNATURE, signing.sign(manifest_bytes, private_key)))
    entries += list(payload.items())
    data = _zip(entries, manifest["created_utc"])

    public = private_key.public_key() if private_key is not None else None
    package = load_package_bytes(data, str(out), public_key=public)  # never ship unverifiable
    _write_atomic(out, data, overwrite)
    return package


def _describe_detector(
    model: bytes, path: str | os.PathLike, eval_path: str | os.PathLike | None
) -> dict[str, Any]:
    """The manifest's detector block; the model must load and give a usable output on a
    rendered frame (``PackageError`` otherwise)."""
    # lazy: onnxruntime loads only when a detector is packaged or flown, not for every package
    from aqr_field.perception.detector import OnnxDetector
    from aqr_field.perception.detector_probe import probe_detector

    try:
        detector = OnnxDetector(model, source=f"--detector {path}")
        probe_detector(detector)
    except AqrError as err:
        raise PackageError(str(err)) from None
    info: dict[str, Any] = {
        "member": DETECTOR,
        "input_size": [int(v) for v in detector.input_size],
        "classes": [detector.names[i] for i in sorted(detector.names)],
        "eval": None,
    }
    if eval_path is not None:
        raw = read_limited(eval_path, _MAX_RUN_FILE_BYTES, f"--detector-eval {eval_path}",
                           PackageError)
        try:
            info["eval"] = _plain(json.loads(raw.decode("utf-8")))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise PackageError(f"--detector-eval {eval_path}: not valid JSON ({err})") from None
        except RecursionError:
            raise PackageError(f"--detector-eval {eval_path}: not valid JSON (nested too "
                               "deeply)") from None
    return info


def _read_input(path: str | os.PathLike, flag: str) -> bytes:
    return read_limited(path, MAX_MEMBER_BYTES, f"{flag} {path}", PackageError)


def _read_run(run_dir: Path) -> dict[str, Any]:
    """``command.txt``, ``config.json``, ``metrics.json`` of a run folder (each optional)."""
    if not run_dir.is_dir():
        raise PackageError(f"--from-run {run_dir}: not a folder")
    run: dict[str, Any] = {"run": run_dir.name}
    command = run_dir / "command.txt"
    if command.is_file():
        run["command"] = _read_input(command, "--from-run").decode("utf-8", "replace").strip()
    for key, name in (("config", "config.json"), ("metrics", "metrics.json")):
        path = run_dir / name
        if not path.is_file():
            continue
        if path.stat().st_size > _MAX_RUN_FILE_BYTES:
            raise PackageError(f"--from-run {path}: larger than {_MAX_RUN_FILE_BYTES} bytes")
        try:
            run[key] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise PackageError(f"--from-run {path}: not valid JSON ({err})") from None
        except RecursionError:
            raise PackageError(f"--from-run {path}: not valid JSON (nested too deeply)") from None
    return run


def _run_epsilon(config: object) -> float:
    """The deployment epsilon a run's config names, else ``DEFAULT_DEPLOYMENT_EPSILON``."""
    if isinstance(config, Mapping):
        for section in (config, config.get("capture")):
            if not isinstance(section, Mapping):
                continue
            for key in ("deployment_epsilon", "capture_eps_end"):
                value = section.get(key)
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    return float(value)
    return DEFAULT_DEPLOYMENT_EPSILON


def _field_of(mission_path: str | os.PathLike, qtable: ScoutQTable) -> dict[str, Any]:
    """The field a package is trained for, from a mission file (bounds or corner, grid)."""

    mission = load_mission(mission_path)
    grid = mission.grid
    if (grid.cols, grid.rows) != (qtable.cols, qtable.rows):
        raise PackageError(
            f"--field {mission_path}: mission grid {grid.cols}x{grid.rows} does not match "
            f"the Q-table's {qtable.cols}x{qtable.rows}"
        )
    return {
        "mission": mission.name,
        "field": _plain(mission.field.model_dump(mode="json", exclude_none=True)),
        "grid": {"cols": grid.cols, "rows": grid.rows},
    }


def _manifest(
    *,
    qtable: ScoutQTable,
    capture: CaptureNet,
    members: Mapping[str, bytes],
    detector: dict[str, Any] | None,
    run: Mapping[str, Any],
    field_info: dict | None,
    package_command: str | None,
    signer: str | None,
) -> dict[str, Any]:
    now = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0)
    manifest: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "created_utc": now.isoformat().replace("+00:00", "Z"),
        "tool": {
            "name": "aqr-field",
            "version": __version__,
            "python": platform.python_version(),
            "numpy": np.__version__,
        },
        "packaging_command": package_command or _this_command(),
        "training": {
            "run": run.get("run"),
            "command": run.get("command") or qtable.metadata.get("command"),
            "config": _plain(run.get("config")),
            "final_metrics": _plain(_final_metrics(run.get("metrics"))),
            "qtable_metadata": _plain(qtable.metadata),
        },
        "field": field_info,
        "scout": {
            "member": QTABLE,
            "grid": {"cols": qtable.cols, "rows": qtable.rows},
            "actions": ["N", "S", "E", "W", "INSPECT"],
            "index": "s = row * cols + col (col 0 westmost, row 0 southmost)",
        },
        "capture": {
            "member": CAPTURE,
            "architecture": capture.architecture(),
            "input": {
                "state": capture.state_kind,
                "dim": capture.state_dim,
                "features": [
                    {"name": name, "range": [0.0, 1.0], "meaning": meaning}
                    for name, meaning in state_features(capture.state_dim)
                ],
                "normalisation": "each feature pre-scaled to [0, 1]; no further "
                "mean/std scaling inside the network",
            },
            "deployment_epsilon": capture.epsilon,
        },
        "detector": detector,
        "members": {
            name: {"sha256": hashlib.sha256(raw).hexdigest(), "size": len(raw)}
            for name, raw in members.items()
        },
    }
    if signer is not None:
        manifest["signature"] = {
            "algorithm": "ed25519",
            "public_key_sha256": signer,
            "member": SIGNATURE,
        }
    return manifest


def _final_metrics(metrics: object) -> object:
    """A run's final metrics: the ``final`` block if it has one, else the whole file."""
    if isinstance(metrics, Mapping) and isinstance(metrics.get("final"), Mapping):
        return metrics["final"]
    return metrics


def _plain(value: object) -> object:
    """JSON-safe copy: numpy scalars to Python, NaN/inf to null, long lists summarised."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if len(value) > _MAX_LIST_IN_MANIFEST:
            return f"<{len(value)} values; see the run folder>"
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def _this_command() -> str:
    argv = [Path(sys.argv[0]).name or "aqr-fly", *sys.argv[1:]]
    return shlex.join(argv)


def _zip(entries: list[tuple[str, bytes]], created_utc: str) -> bytes:
    stamp = _dt.datetime.fromisoformat(created_utc.replace("Z", "+00:00"))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, raw in entries:
            info = zipfile.ZipInfo(name, date_time=stamp.timetuple()[:6])
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, raw)
    return buf.getvalue()


def _write_atomic(out: Path, data: bytes, overwrite: bool) -> None:
    """Never half a package at ``out``; without ``overwrite`` never over an existing file."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(out, data, overwrite=overwrite)
    except FileExistsError:
        raise PackageError(f"--out {out}: already exists (pass --force to overwrite)") from None
    except OSError as err:
        raise PackageError(f"--out {out}: cannot write ({err.strerror or err})") from None
