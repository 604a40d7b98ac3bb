"""The picture a MAVLink camera serves over HTTP (its capture info's ``file_url``), decoded.

PX4-compatible cameras report each photo's URL in CAMERA_IMAGE_CAPTURED; where it is an
``http(s)://`` URL on the camera's own web server, the capture drone downloads it into
the dataset. Anything else (an SD-card path, no URL) leaves the frame pose-only.
"""

from __future__ import annotations

import urllib.error
import urllib.request

import cv2
import numpy as np

from aqr_field.errors import VehicleError

__all__ = ["MAX_IMAGE_BYTES", "DOWNLOAD_TIMEOUT_S", "fetch_capture_image", "is_http_url"]

MAX_IMAGE_BYTES = 64 * 1024 * 1024  # a 61-Mpx JPEG is ~30 MB
DOWNLOAD_TIMEOUT_S = 10.0


def is_http_url(url: str | None) -> bool:
    return bool(url) and url.lower().startswith(("http://", "https://"))


def fetch_capture_image(url: str, timeout_s: float = DOWNLOAD_TIMEOUT_S) -> np.ndarray:
    """The BGR image at ``url``; ``VehicleError`` (one line) when it cannot be had."""
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as response:  # noqa: S310 - http(s) only
            raw = response.read(MAX_IMAGE_BYTES + 1)
    except (urllib.error.URLError, OSError, ValueError) as err:
        reason = getattr(err, "reason", None) or err
        raise VehicleError(f"camera image {url}: cannot download ({reason})") from None
    if len(raw) > MAX_IMAGE_BYTES:
        raise VehicleError(f"camera image {url}: larger than {MAX_IMAGE_BYTES} bytes")
    image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise VehicleError(f"camera image {url}: not an image OpenCV can decode")
    return image
