"""Capture photos: the image a MAVLink camera serves over HTTP goes into the frame."""

from __future__ import annotations

import asyncio
import functools
import http.server
import threading

import cv2
import numpy as np
import pytest

from aqr_field.errors import VehicleError
from aqr_field.vehicles.camera_download import fetch_capture_image
from aqr_field.vehicles.mavsdk_backend import MavsdkVehicle


@pytest.fixture
def camera_server(tmp_path):
    """A camera's web server on loopback, serving the folder ``tmp_path``."""

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    handler = functools.partial(Quiet, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_a_served_photo_is_downloaded_and_decoded(tmp_path, camera_server):
    image = np.random.default_rng(0).integers(0, 255, (36, 64, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "IMG_0001.png"), image)
    got = fetch_capture_image(f"{camera_server}/IMG_0001.png")
    np.testing.assert_array_equal(got, image)  # PNG: lossless


def test_missing_or_undecodable_photos_are_one_line_errors(tmp_path, camera_server):
    (tmp_path / "notes.txt").write_text("not a picture")
    with pytest.raises(VehicleError, match="cannot download") as missing:
        fetch_capture_image(f"{camera_server}/IMG_0002.jpg")
    with pytest.raises(VehicleError, match="not an image") as garbage:
        fetch_capture_image(f"{camera_server}/notes.txt")
    assert "\n" not in str(missing.value) + str(garbage.value)


def test_a_vehicle_without_an_http_url_says_pose_only_once(tmp_path, camera_server):
    vehicle = MavsdkVehicle("capture", "udpin://127.0.0.1:14999")
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))

    async def run():
        metas = [{}, {}, {}]
        images = [
            await vehicle._download("/DCIM/100/IMG_1.JPG", metas[0]),
            await vehicle._download(None, metas[1]),
            await vehicle._download(f"{camera_server}/a.png", metas[2]),
        ]
        return images, metas

    images, metas = asyncio.run(run())
    assert images[0] is None and images[1] is None and images[2].shape == (8, 8, 3)
    assert "no HTTP image URL" in metas[0]["note"] and "note" not in metas[1]
