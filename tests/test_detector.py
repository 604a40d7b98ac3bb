"""The ONNX detector: hand-built graphs in the Ultralytics layout decode into the expected boxes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from aqr_field.errors import DetectorError
from aqr_field.perception.detector import (
    OnnxDetector,
    class_id_of_name,
    decode,
    letterbox,
    nms,
    scale_boxes,
)


def constant_model(output: np.ndarray, size=(64, 48), names=None) -> bytes:
    """An ONNX model whose output is ``output`` whatever the [1, 3, h, w] input is.

    The output is the constant plus 0 x the input's mean, so the graph uses its input
    the way a real detector does.
    """
    w, h = size
    const = numpy_helper.from_array(output.astype(np.float32), "const")
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Add", ["const", "nothing"], ["output0"]),
    ]
    graph = helper.make_graph(
        nodes,
        "constant",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(output.shape))],
        initializer=[const, numpy_helper.from_array(np.zeros((), np.float32), "zero")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    if names is not None:
        helper.set_model_props(model, {"names": repr(names)})
    onnx.checker.check_model(model)
    return model.SerializeToString()


def ultralytics_output(rows: list[tuple], nc: int, n: int = 20) -> np.ndarray:
    """[1, 4 + nc, n]: one anchor per row (cx, cy, w, h, class, score), the rest zero."""
    out = np.zeros((1, 4 + nc, n), np.float32)
    for a, (cx, cy, w, h, cls, score) in enumerate(rows):
        out[0, :4, a] = (cx, cy, w, h)
        out[0, 4 + cls, a] = score
    return out


def test_hand_built_graph_decodes_into_the_expected_boxes():
    # 64x48 input; source 128x72 -> scale 0.5, resized 64x36, padded 6 px top and bottom
    rows = [
        (20, 24, 10, 8, 1, 0.9),  # diseased
        (21, 24, 10, 8, 1, 0.6),  # same plant, lower score: NMS drops it (IoU 0.82)
        (21, 24, 10, 8, 2, 0.5),  # same place, other class: class-wise NMS keeps it
        (40, 30, 6, 6, 0, 0.8),  # healthy
        (50, 20, 4, 4, 1, 0.2),  # under conf 0.25
    ]
    names = {0: "healthy", 1: "rust", 2: "dry"}
    model = constant_model(ultralytics_output(rows, nc=3), names=names)
    det = OnnxDetector(model, conf=0.25, iou=0.5)
    assert det.input_size == (64, 48)
    assert det.class_map == {0: 0, 1: 1, 2: 2}
    found = det.detect(np.zeros((72, 128, 3), np.uint8))

    def source(cx, cy, w, h):  # input pixels -> source pixels, by hand
        x0, y0, x1, y1 = cx - w / 2, cy - h / 2 - 6, cx + w / 2, cy + h / 2 - 6
        return [x0 / 0.5, y0 / 0.5, x1 / 0.5, y1 / 0.5]

    np.testing.assert_allclose(found.confidence, [0.9, 0.8, 0.5], rtol=1e-6)
    np.testing.assert_array_equal(found.class_id, [1, 0, 2])
    np.testing.assert_allclose(
        found.xyxy, [source(20, 24, 10, 8), source(40, 30, 6, 6), source(21, 24, 10, 8)], atol=1e-4
    )


def test_class_names_map_onto_the_project_classes_and_others_are_ignored():
    # a 4-class model: class 0 'person' means nothing here, even with the best score
    rows = [(20, 20, 8, 8, 0, 0.95), (20, 20, 8, 8, 3, 0.7)]
    out = ultralytics_output(rows, nc=4)
    out[0, 4 + 1, 0] = 0.4  # anchor 0's best meaningful class is 'Coffee Leaf Rust'
    model = constant_model(out, names={0: "person", 1: "Coffee Leaf Rust", 2: "tree", 3: "dead"})
    det = OnnxDetector(model, conf=0.3, iou=0.5)
    assert det.class_map == {1: 1, 2: 0, 3: 2}
    found = det.detect(np.zeros((48, 64, 3), np.uint8))
    np.testing.assert_array_equal(found.class_id, [2, 1])
    np.testing.assert_allclose(found.confidence, [0.7, 0.4], rtol=1e-6)


def test_class_names_argument_overrides_the_metadata():
    rows = [(20, 20, 8, 8, 0, 0.9)]
    model = constant_model(ultralytics_output(rows, nc=2), names={0: "healthy", 1: "diseased"})
    det = OnnxDetector(model, class_names=["infected", "plant"])
    assert det.class_map == {0: 1, 1: 0}
    assert det.detect(np.zeros((48, 64, 3), np.uint8)).class_id.tolist() == [1]


@pytest.mark.parametrize(
    ("name", "expected"),
    [("leaf_rust", 1), ("Disease", 1), ("infected", 1), ("unhealthy", 1), ("dead", 2),
     ("dry", 2), ("dead_plant", 2), ("healthy", 0), ("plant", 0), ("tree", 0), ("person", None)],
)
def test_class_name_synonyms(name, expected):
    assert class_id_of_name(name) == expected


def test_wrong_output_shape_is_refused_with_one_line():
    model = constant_model(np.zeros((1, 20, 7), np.float32))  # [1, N, 4 + nc]: transposed
    with pytest.raises(DetectorError) as err:
        OnnxDetector(model, class_names=["healthy", "diseased", "dead"])
    assert "\n" not in str(err.value)
    assert "for its 3 class names: expected [1, 7, N]" in str(err.value)
    with pytest.raises(DetectorError, match=r"output shape \[20, 7\] is not \[1, 4 \+ nc, N\]"):
        OnnxDetector(constant_model(np.zeros((20, 7), np.float32)))


def test_a_model_with_no_positive_class_is_refused_with_one_line():
    model = constant_model(np.zeros((1, 6, 10), np.float32), names={0: "healthy", 1: "person"})
    with pytest.raises(DetectorError, match="no class means diseased or dead") as err:
        OnnxDetector(model)
    assert "\n" not in str(err.value)


def test_unreadable_model_is_refused_with_one_line(tmp_path):
    with pytest.raises(DetectorError, match="not a readable ONNX model") as err:
        OnnxDetector(b"not a model")
    assert "\n" not in str(err.value)
    with pytest.raises(DetectorError, match="missing.onnx"):
        OnnxDetector(tmp_path / "missing.onnx")
    with pytest.raises(DetectorError, match="conf"):
        OnnxDetector(b"", conf=1.5)


def test_letterbox_pads_centred_and_scale_boxes_inverts_it():
    image = np.full((100, 200, 3), 255, np.uint8)
    image[:, :, 0] = 0  # BGR: yellow -> RGB (1, 1, 0)
    tensor, scale, pad = letterbox(image, (64, 64))
    assert tensor.shape == (1, 3, 64, 64) and tensor.dtype == np.float32
    assert scale == pytest.approx(0.32) and pad == (0, 16)
    assert tensor[0, :, 32, 32].tolist() == [1.0, 1.0, 0.0]
    assert tensor[0, 0, 5, 32] == pytest.approx(114 / 255)  # the pad
    source = np.array([[10.0, 20.0, 150.0, 90.0]])
    as_input = source * scale + [pad[0], pad[1], pad[0], pad[1]]
    np.testing.assert_allclose(scale_boxes(as_input, scale, pad, image.shape), source)


def test_decode_and_nms_on_a_small_case():
    out = ultralytics_output([(10, 10, 4, 4, 0, 0.9), (11, 10, 4, 4, 0, 0.8),
                              (30, 30, 4, 4, 1, 0.7)], nc=2, n=5)
    xyxy, scores, classes = decode(out, 0.5)
    np.testing.assert_allclose(xyxy[0], [8, 8, 12, 12])
    assert classes.tolist() == [0, 0, 1]
    assert nms(xyxy, scores, classes, iou=0.5).tolist() == [0, 2]  # IoU 0.6 > 0.5
    assert nms(xyxy, scores, classes, iou=0.7).tolist() == [0, 1, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), 0.5).size == 0


def test_the_shipped_detector_loads_with_its_classes():
    det = OnnxDetector(Path(__file__).resolve().parent.parent / "policies" / "detector.onnx")
    assert det.input_size == (640, 368)
    assert det.names == {0: "healthy", 1: "diseased", 2: "dead"}
    assert det.class_map == {0: 0, 1: 1, 2: 2}
    assert det.model_bytes < 2_000_000
    assert len(det.detect(np.full((360, 640, 3), 114, np.uint8))) == 0  # nothing on bare grey
