"""Scout frame sources behind one interface: the simulator's renderer, or OpenCV ``VideoCapture``.

A source hands out ``RawFrame``s (a BGR image and the wall-clock instant it was
received, which ``Clock.at_monotonic`` turns into vehicle time);
``perception.pose_history.PoseHistory`` pairs each with the vehicle pose at exposure
(receipt time minus the camera's latency), interpolated from telemetry. Sources:

- ``SimFrameSource``: the renderer draws what the scout's camera sees from the drone's
  *true* pose at the mission's camera size and FoV (the georeferencing then works from
  the *estimated* pose, as on a real drone);
- ``VideoFrameSource``: ``cv2.VideoCapture`` on a device index, a video file, an
  RTSP/UDP/HTTP URL or a GStreamer pipeline string (``... ! appsink``). A live source
  is drained by a reader thread that keeps only the newest frame (a stream read slower
  than it arrives would lag ever more); a file is played one frame per request.

A source that cannot open raises ``CameraError`` (one line); a frame that does not
decode to an image is skipped and counted (``undecodable``); a source that delivers
nothing new returns ``None`` and the caller decides when it has stopped.
"""

from __future__ import annotations

import abc
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from aqr_field.errors import CameraError, ConfigError
from aqr_field.field.camera import Camera, camera_extrinsics
from aqr_field.mission import Mission
from aqr_field.vehicles.base import CameraPoseStamp
from sim_backend.renderer import render

__all__ = [
    "FrameSource",
    "RawFrame",
    "SimFrameSource",
    "VideoFrameSource",
    "describe_source",
    "is_live_source",
    "scout_frame_source",
]

MAX_SKIPPED_FRAMES = 25  # failed reads in a row that mean the source has ended


@dataclass(frozen=True)
class RawFrame:
    image: np.ndarray  # BGR uint8 (height, width, 3)
    received_mono: float  # time.monotonic() at receipt; Clock.at_monotonic gives vehicle time


class FrameSource(abc.ABC):
    """Where the scout's frames come from."""

    def __init__(self, camera: Camera):
        self.camera = camera  # the frames' intrinsics (size and FoV)
        self.delivered = 0
        self.undecodable = 0

    @abc.abstractmethod
    def open(self) -> None:
        """Start the source; ``CameraError`` (one line) when it cannot."""

    @abc.abstractmethod
    def read(self) -> RawFrame | None:
        """The next frame, or None when nothing new arrived (blocking; call in a thread)."""

    def close(self) -> None:  # noqa: B027 - optional: only devices hold something to release
        """Release the device; the default has nothing to release."""

    def _decoded(self, image: Any, received_mono: float) -> RawFrame | None:
        """A frame of the source's size, or None (counted) when it is not an image."""
        ok = (
            isinstance(image, np.ndarray)
            and image.dtype == np.uint8
            and image.ndim == 3
            and image.shape[2] == 3
            and image.shape[0] > 0
            and image.shape[1] > 0
        )
        if not ok:
            self.undecodable += 1
            return None
        h, w = image.shape[:2]
        if (w, h) != (self.camera.width_px, self.camera.height_px):
            image = cv2.resize(image, (self.camera.width_px, self.camera.height_px))
        self.delivered += 1
        return RawFrame(image, received_mono)


class SimFrameSource(FrameSource):
    """The renderer's view from a simulated drone's true pose (``sim_backend.world``)."""

    def __init__(
        self,
        world: Any,
        drone_name: str,
        camera: Camera,
        *,
        row_heading_deg: float = 0.0,
        seed: int = 0,
    ):
        super().__init__(camera)
        self.world = world
        self.drone_name = drone_name
        self.row_heading_deg = row_heading_deg
        self._rng = np.random.default_rng(seed)

    def open(self) -> None:
        if self.drone_name not in self.world.vehicles:
            raise CameraError(f"scout.camera: source sim: no simulated drone {self.drone_name!r}")

    def read(self) -> RawFrame | None:
        drone = self.world.vehicles[self.drone_name]
        e, n, u = drone.true_enu()
        t = time.monotonic()
        pose = CameraPoseStamp(e, n, u - drone.home[2], drone.yaw_deg, drone.gimbal_pitch_deg)
        cam = self.camera
        R, tvec = camera_extrinsics(pose)
        half_diag = math.atan(math.hypot(cam.width_px, cam.height_px) / 2 / cam.focal_px)
        off = min(math.radians(89.0), math.radians(90.0 + pose.pitch_deg) + half_diag)
        reach = min(80.0, max(6.0, pose.up_m * math.tan(off) + 2.0))
        plants = self.world.plants
        view = plants.subset(np.asarray(plants.query_radius(e, n, reach), dtype=int))
        image = render(
            cam.intrinsics(),
            R,
            tvec,
            cam.width_px,
            cam.height_px,
            view,
            int(self._rng.integers(2**63)),
            row_heading_deg=self.row_heading_deg,
            markers=getattr(self.world, "markers", ()),
        )
        return self._decoded(image, t)


def is_live_source(source: str | int) -> bool:
    """A device, stream URL or pipeline (drained by a thread), not a file played on request."""
    if isinstance(source, int):
        return True
    return "://" in source or "!" in source


def describe_source(source: str | int) -> str:
    """A short name of a ``scout.camera.source`` for the journal and the summary."""
    if source == "sim":
        return "the simulator's renderer"
    if isinstance(source, int):
        return f"camera device {source}"
    if "!" in source:
        return "GStreamer pipeline"
    if "://" in source:
        return f"stream {source.split('://')[0]}://..."
    return f"video file {Path(source).name}"


class VideoFrameSource(FrameSource):
    """``cv2.VideoCapture`` on a device, file, stream URL or GStreamer pipeline."""

    def __init__(self, source: str | int, camera: Camera):
        super().__init__(camera)
        self.source = source
        self.live = is_live_source(source)
        self._cap: Any = None
        self._latest: RawFrame | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ended = False

    def open(self) -> None:
        what = describe_source(self.source)
        if isinstance(self.source, str) and not self.live and not Path(self.source).is_file():
            raise CameraError(f"scout.camera.source: {what}: no such file")
        if isinstance(self.source, str) and "!" in self.source:
            cap = cv2.VideoCapture(self.source, cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(self.source)
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"scout.camera.source: {what}: OpenCV cannot open it")
        self._cap = cap
        if self.live:
            self._thread = threading.Thread(target=self._drain, name="scout-camera", daemon=True)
            self._thread.start()

    def _grab(self) -> RawFrame | None:
        """The next decodable frame; None (and ``ended``) when the source has no more.

        A failed read followed by a good one was a frame that did not decode (counted in
        ``undecodable``); ``MAX_SKIPPED_FRAMES`` failures in a row, or a file read past
        its frame count, is the end.
        """
        failures = 0
        while failures < MAX_SKIPPED_FRAMES and not self._stop.is_set():
            ok, image = self._cap.read()
            t = time.monotonic()
            if ok:
                self.undecodable += failures
                failures = 0
                frame = self._decoded(image, t)
                if frame is not None:
                    return frame
                continue
            failures += 1
            if not self.live:
                count = self._cap.get(cv2.CAP_PROP_FRAME_COUNT)
                if count > 0 and self.delivered + self.undecodable + failures >= count:
                    break
        self._ended = True
        return None

    def _drain(self) -> None:
        while not self._stop.is_set() and not self._ended:
            frame = self._grab()
            if frame is not None:
                with self._lock:
                    self._latest = frame

    def read(self) -> RawFrame | None:
        if self._cap is None:
            return None
        if self.live:
            with self._lock:
                frame, self._latest = self._latest, None
            return frame
        return None if self._ended else self._grab()

    @property
    def ended(self) -> bool:
        """The source said it has no more frames (end of file, stream closed)."""
        return self._ended

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def scout_frame_source(
    mission: Mission,
    *,
    world: Any,
    drone_name: str,
    row_heading_deg: float = 0.0,
) -> FrameSource:
    """The frame source ``scout.camera`` names; ``ConfigError`` for ``sim`` without a simulator."""
    c = mission.scout.camera
    camera = Camera(c.width, c.height, c.hfov_deg)
    if c.source == "sim":
        if world is None:
            raise ConfigError(
                "scout.camera.source: sim needs the simulator; on a real vehicle give the "
                "camera's device index, video file, stream URL or GStreamer pipeline"
            )
        return SimFrameSource(
            world, drone_name, camera, row_heading_deg=row_heading_deg, seed=mission.sim.seed
        )
    source = c.source
    if isinstance(source, str) and not is_live_source(source):
        source = str(mission.resolve(source))
    return VideoFrameSource(source, camera)
