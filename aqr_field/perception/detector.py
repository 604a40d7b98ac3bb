"""The flight-time detector: an ONNX model in the Ultralytics export layout, run by onnxruntime.

SPEC ("Perception"): input letterboxed RGB, NCHW float32 in [0, 1]; output
``[1, 4 + nc, N]`` (``cx, cy, w, h`` in input pixels, then one score per class, as
Ultralytics YOLOv8/YOLO11 export it), class-wise NMS after. A user's own Ultralytics
export drops in: its class names come from the model's ``names`` metadata (or the
caller) and are mapped onto the project's healthy / diseased / dead. No torch here:
flight loads this module.

The pure steps mirror Ultralytics ``utils/ops.py`` one job each: :func:`letterbox`,
:func:`decode`, :func:`nms`, :func:`scale_boxes` (:func:`postprocess` chains the last
three, for any runtime); :class:`OnnxDetector` runs the model between them.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
from onnxruntime.capi import onnxruntime_pybind11_state as ort_state

from aqr_field.bounded_read import FileRefused, read_bounded
from aqr_field.errors import DetectorError
from aqr_field.perception.detections import CLASS_NAMES, POSITIVE_CLASSES, Detections

__all__ = [
    "OnnxDetector",
    "class_id_of_name",
    "decode",
    "letterbox",
    "nms",
    "output_problem",
    "postprocess",
    "scale_boxes",
    "PAD_VALUE",
    "MAX_DETECTIONS",
]

PAD_VALUE = 114  # the grey Ultralytics pads letterboxes with
MAX_DETECTIONS = 300  # per image after NMS, as Ultralytics' default max_det
DYNAMIC_INPUT = (640, 640)  # input size of a model exported with dynamic axes
MAX_MODEL_BYTES = 64 * 1024 * 1024  # as a package's detector member; /dev/zero is refused
_LOAD_ERRORS = (ort_state.Fail, ort_state.InvalidProtobuf, ort_state.InvalidGraph,
                ort_state.InvalidArgument, ort_state.NotImplemented, ort_state.NoSuchFile)
_RUN_ERRORS = (ort_state.RuntimeException, ort_state.Fail, ort_state.InvalidArgument)

# Words in a class name, checked dead first, then diseased, then healthy, so
# "dead_plant" is dead and "unhealthy" is diseased. Any other name is ignored.
_DEAD_WORDS = frozenset({"dead", "dry", "dried", "withered", "wilted", "necrotic"})
_DISEASED_WORDS = frozenset({
    "diseased", "disease", "rust", "infected", "infection", "sick", "unhealthy", "blight",
    "miner", "cercospora", "phoma", "spot", "lesion", "damaged", "positive",
})
_HEALTHY_WORDS = frozenset({"healthy", "plant", "tree", "coffee", "bush", "normal", "ok"})


def class_id_of_name(name: str) -> int | None:
    """The project class (0 healthy, 1 diseased, 2 dead) a model's class name means, or None.

    ``'leaf_rust'``, ``'Coffee Rust'``, ``'infected'`` -> 1; ``'dead'``, ``'dry'`` -> 2;
    ``'healthy'``, ``'plant'``, ``'tree'`` -> 0; ``'person'`` -> None.
    """
    words = set(re.split(r"[^a-z]+", str(name).lower())) - {""}
    for class_id, vocabulary in ((2, _DEAD_WORDS), (1, _DISEASED_WORDS), (0, _HEALTHY_WORDS)):
        if words & vocabulary:
            return class_id
    return None


def letterbox(
    image_bgr: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, float, tuple[int, int]]:
    """Resize keeping the aspect ratio, pad to ``size``, and make the network's input.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8
        An OpenCV frame.
    size : (width, height)
        The model's input size, pixels.

    Returns
    -------
    tensor : (1, 3, height, width) float32
        RGB in [0, 1], padded with grey 114 centred as Ultralytics pads.
    scale : float
        Input pixels per source pixel.
    pad : (left, top)
        Padding in input pixels.
    """
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
        raise ValueError(f"letterbox: need an (H, W, 3) image, got shape {image_bgr.shape}")
    width, height = size
    src_h, src_w = image_bgr.shape[:2]
    scale = min(width / src_w, height / src_h)
    new_w, new_h = round(src_w * scale), round(src_h * scale)
    dw, dh = (width - new_w) / 2, (height - new_h) / 2
    left, top = round(dw - 0.1), round(dh - 0.1)  # Ultralytics' split of an odd pad
    resized = (
        image_bgr
        if (new_w, new_h) == (src_w, src_h)
        else cv2.resize(image_bgr, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    )
    canvas = cv2.copyMakeBorder(
        resized, top, height - new_h - top, left, width - new_w - left,
        cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3,
    )
    rgb = cv2.cvtColor(canvas, cv2.COLOR_BGR2RGB)
    tensor = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0
    return tensor, scale, (left, top)


def decode(
    output: np.ndarray, conf: float, class_columns: Sequence[int] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate boxes from the raw output, best class per anchor, above ``conf``.

    Parameters
    ----------
    output : (1, 4 + nc, N) float
        Ultralytics layout: rows ``cx, cy, w, h`` (input pixels), then nc class scores.
    conf : float
        Keep anchors whose best score is strictly above this.
    class_columns : indices into the nc classes, optional
        Only these classes compete (a model's classes with no project meaning do not).

    Returns
    -------
    xyxy : (M, 4) float32
        Corners in input pixels.
    scores : (M,) float32
    classes : (M,) int
        Indices into the model's nc classes.
    """
    if output.ndim != 3 or output.shape[0] != 1 or output.shape[1] < 5:
        raise ValueError(f"decode: need a [1, 4 + nc, N] output, got {list(output.shape)}")
    pred = output[0]
    columns = np.arange(pred.shape[0] - 4) if class_columns is None else np.asarray(class_columns)
    class_scores = pred[4 + columns]  # (k, N)
    best = class_scores.argmax(axis=0)
    scores = class_scores[best, np.arange(pred.shape[1])]
    keep = scores > conf
    cx, cy, w, h = pred[:4, keep]
    xyxy = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    return xyxy.astype(np.float32), scores[keep].astype(np.float32), columns[best[keep]]


def nms(
    xyxy: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou: float,
    max_detections: int = MAX_DETECTIONS,
) -> np.ndarray:
    """Indices kept by class-wise non-maximum suppression, best score first.

    Parameters
    ----------
    xyxy : (M, 4) corners; scores : (M,); classes : (M,) int
    iou : a box overlapping a better box of its own class by more than this is dropped.

    Returns
    -------
    (K,) int, K <= ``max_detections``.
    """
    if len(scores) == 0:
        return np.zeros(0, dtype=int)
    xywh = np.column_stack([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]]).astype(np.float64)
    keep = cv2.dnn.NMSBoxesBatched(
        xywh.tolist(), scores.astype(float).tolist(), classes.astype(int).tolist(), 0.0, iou
    )
    keep = np.asarray(keep, dtype=int).reshape(-1)
    keep = keep[np.argsort(-scores[keep], kind="stable")]
    return keep[:max_detections]


def scale_boxes(
    xyxy: np.ndarray, scale: float, pad: tuple[int, int], source_shape: tuple[int, ...]
) -> np.ndarray:
    """Boxes from letterboxed input pixels back to source pixels, clipped to the image.

    ``xyxy`` (M, 4) input pixels; ``scale`` and ``pad`` from :func:`letterbox`;
    ``source_shape`` the source image's ``(H, W[, 3])``. Returns (M, 4) float64.
    """
    out = np.asarray(xyxy, dtype=np.float64).copy()
    out[:, [0, 2]] = (out[:, [0, 2]] - pad[0]) / scale
    out[:, [1, 3]] = (out[:, [1, 3]] - pad[1]) / scale
    out[:, [0, 2]] = out[:, [0, 2]].clip(0, source_shape[1])
    out[:, [1, 3]] = out[:, [1, 3]].clip(0, source_shape[0])
    return out


def postprocess(
    output: np.ndarray, scale: float, pad: tuple[int, int], source_shape: tuple[int, ...],
    conf: float, iou: float, class_columns: Sequence[int] | None = None,
    project_ids: np.ndarray | None = None,
) -> Detections:
    """A raw ``[1, 4 + nc, N]`` output to source-pixel detections: decode, NMS, scale.

    ``class_columns`` as for :func:`decode`; ``project_ids`` (nc,) maps the model's
    classes onto the project's (default: the same ids).
    """
    xyxy, scores, classes = decode(output, conf, class_columns)
    keep = nms(xyxy, scores, classes, iou)
    if keep.size == 0:
        return Detections.empty()
    ids = classes[keep] if project_ids is None else np.asarray(project_ids)[classes[keep]]
    return Detections(
        scale_boxes(xyxy[keep], scale, pad, source_shape),
        scores[keep].astype(np.float64),
        ids.astype(int),
    )


def output_problem(output: np.ndarray) -> str | None:
    """What makes a raw ``[1, 4 + nc, N]`` output unusable, or None.

    A value that is not finite (inf, NaN) anywhere, or a class score outside [0, 1]
    (Ultralytics exports sigmoid scores): such a model would map nothing (NaN scores pass
    no threshold) or everything (inf), without a word, so its frames are refused instead.
    """
    bad = ~np.isfinite(output)
    if bad.any():
        kinds = [name for name, hit in (("NaN", np.isnan(output).any()),
                                        ("inf", np.isinf(output).any())) if hit]
        return (f"{int(bad.sum())} of its {output.size} output values are not finite "
                f"({', '.join(kinds)})")
    scores = output[0, 4:]
    if scores.size and (scores.min() < 0.0 or scores.max() > 1.0):
        return (f"class scores outside [0, 1] ({float(scores.min()):.3g} to "
                f"{float(scores.max()):.3g}): not the export's sigmoid scores")
    return None


def _names_from(
    session: ort.InferenceSession, class_names: Mapping[int, str] | Sequence[str] | None
) -> dict[int, str] | None:
    """Class names: the argument if given, else the model's ``names`` metadata, else None."""
    if class_names is not None:
        if isinstance(class_names, Mapping):
            return {int(k): str(v) for k, v in class_names.items()}
        return dict(enumerate(str(v) for v in class_names))
    raw = session.get_modelmeta().custom_metadata_map.get("names")
    if raw is None:
        return None
    try:
        names = ast.literal_eval(raw)  # Ultralytics writes str(dict): "{0: 'a', 1: 'b'}"
    except (ValueError, SyntaxError):
        names = None
    if isinstance(names, (list, tuple)):
        names = dict(enumerate(names))
    if not isinstance(names, dict):
        raise DetectorError(f"model metadata 'names': not a dict or list literal: {raw[:60]!r}")
    return {int(k): str(v) for k, v in names.items()}


def _input_size(session: ort.InferenceSession) -> tuple[int, int]:
    """(width, height) from the model's NCHW input shape (dynamic axes: 640 x 640)."""
    shape = session.get_inputs()[0].shape
    if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
        raise DetectorError(f"model input: need [1, 3, H, W], got {shape}")
    h, w = shape[2], shape[3]
    if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
        return w, h
    return DYNAMIC_INPUT


class OnnxDetector:
    """A detector in the Ultralytics ONNX layout, run by onnxruntime on CPU.

    Parameters
    ----------
    model : path or bytes
        The ``.onnx`` file or its contents.
    conf : float
        Score threshold, in (0, 1).
    iou : float
        Class-wise NMS overlap threshold, in (0, 1).
    class_names : {index: name} or [name, ...], optional
        Overrides the model's ``names`` metadata; without either, classes 0, 1, 2 are
        the project's healthy, diseased, dead.
    threads : int, optional
        onnxruntime intra-op threads (default: onnxruntime's choice).
    source : str, optional
        What the errors name (default: the path, or ``model bytes``): the package member
        a packaged model came from, so a refusal says which file to fix.

    Raises
    ------
    DetectorError
        One line: the model cannot be read, its output is not ``[1, 4 + nc, N]``, or none
        of its classes means diseased or dead.
    """

    def __init__(
        self,
        model: str | Path | bytes,
        *,
        conf: float = 0.25,
        iou: float = 0.5,
        class_names: Mapping[int, str] | Sequence[str] | None = None,
        threads: int | None = None,
        source: str | None = None,
    ):
        for key, value in (("conf", conf), ("iou", iou)):
            if not 0.0 < float(value) < 1.0:
                raise DetectorError(f"detector {key}: must be in (0, 1), got {value}")
        self.conf, self.iou = float(conf), float(iou)
        label = source or ("model bytes" if isinstance(model, bytes) else str(model))
        self.source = label
        options = ort.SessionOptions()
        options.log_severity_level = 3  # onnxruntime's own warnings are not the user's problem
        if threads is not None:
            options.intra_op_num_threads = int(threads)
            options.inter_op_num_threads = 1
        try:
            payload = model if isinstance(model, bytes) else read_bounded(model, MAX_MODEL_BYTES)
            self._session = ort.InferenceSession(
                payload, options, providers=["CPUExecutionProvider"]
            )
        except (OSError, FileRefused, *_LOAD_ERRORS) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise DetectorError(f"{label}: not a readable ONNX model: {first}") from None
        self.model_bytes = len(payload)
        self.metadata: dict[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
        self._input_name = self._session.get_inputs()[0].name
        self.input_size = _input_size(self._session)

        names = _names_from(self._session, class_names)
        probe = self._run(np.zeros((1, 3, self.input_size[1], self.input_size[0]), np.float32))
        layout = "[1, 4 + nc, N] (the Ultralytics YOLOv8/YOLO11 export layout)"
        if probe.ndim != 3 or probe.shape[0] != 1 or probe.shape[1] < 5:
            raise DetectorError(f"{label}: output shape {list(probe.shape)} is not {layout}")
        if names is not None and probe.shape[1] != 4 + len(names):
            raise DetectorError(
                f"{label}: output shape {list(probe.shape)} is not {layout} for its "
                f"{len(names)} class names: expected [1, {4 + len(names)}, N]"
            )
        self.num_classes = int(probe.shape[1] - 4)
        self.num_anchors = int(probe.shape[2])
        if names is None:
            names = {i: CLASS_NAMES[i] for i in range(min(self.num_classes, len(CLASS_NAMES)))}
        elif sorted(names) != list(range(self.num_classes)):
            raise DetectorError(f"{label}: class names must be indexed 0..{self.num_classes - 1}")
        self.names: dict[int, str] = names
        # model class index -> project class id, for the classes that mean something here
        self.class_map: dict[int, int] = {
            i: cid for i, n in sorted(names.items()) if (cid := class_id_of_name(n)) is not None
        }
        if not any(cid in POSITIVE_CLASSES for cid in self.class_map.values()):
            raise DetectorError(
                f"{label}: no class means diseased or dead (classes: "
                f"{', '.join(names[i] for i in sorted(names))})"
            )
        self._columns = np.array(sorted(self.class_map), dtype=int)
        self._project_id = np.zeros(self.num_classes, dtype=int)
        for i, cid in self.class_map.items():
            self._project_id[i] = cid

    def _run(self, tensor: np.ndarray) -> np.ndarray:
        try:
            return np.asarray(self._session.run(None, {self._input_name: tensor})[0])
        except _RUN_ERRORS as err:
            first = str(err).strip().splitlines()[0]
            raise DetectorError(f"{self.source}: inference failed: {first}") from None

    def detect(self, image_bgr: np.ndarray) -> Detections:
        """Boxes of one BGR frame, in its own pixels, with project class ids.

        ``DetectorError`` when the model's output for it is unusable (``output_problem``).
        """
        tensor, scale, pad = letterbox(image_bgr, self.input_size)
        output = self._run(tensor)
        if problem := output_problem(output):
            raise DetectorError(f"{self.source}: {problem}")
        return postprocess(output, scale, pad, image_bgr.shape, self.conf, self.iou,
                           self._columns, self._project_id)
