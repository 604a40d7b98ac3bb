"""A detector tried on one rendered scout frame before anything trusts it (``check``, ``package``).

Loading a model runs it once on a blank input (``OnnxDetector``); a model can pass that
and still give inf or NaN on a real-looking frame (a division by the image's contrast,
a broken normalisation). This renders a nadir frame of a small simulated plantation at
scout altitude and refuses the model when its output for it is unusable
(``detector.output_problem``), in one line, before a flight maps nothing from it.
"""

from __future__ import annotations

from aqr_field.errors import DetectorError
from aqr_field.field.camera import Camera, camera_extrinsics
from aqr_field.perception.detector import OnnxDetector
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.plantation import generate_plantation
from sim_backend.renderer import render

__all__ = ["PROBE_ALT_M", "probe_detector"]

PROBE_ALT_M = 15.0  # the demo's scout altitude
PROBE_HFOV_DEG = 60.0


def probe_detector(detector: OnnxDetector) -> None:
    """Run ``detector`` on a rendered frame at its own input size; ``DetectorError``
    (naming the model and the problem) when its output is not finite or degenerate."""
    plants = generate_plantation(0, rows=8, plants_per_row=20)
    width, height = detector.input_size
    camera = Camera(width, height, PROBE_HFOV_DEG)
    pose = CameraPoseStamp(plants.width_m / 2, plants.length_m / 2, PROBE_ALT_M, 0.0, -90.0)
    R, t = camera_extrinsics(pose)
    frame = render(camera.intrinsics(), R, t, width, height, plants, 0)
    try:
        detector.detect(frame)
    except DetectorError as err:
        raise DetectorError(f"on a rendered scout frame: {err}") from None
