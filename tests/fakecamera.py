"""Chromium's fake camera for the browser tests: a rendered walk as a Y4M video, each frame's
number coded in its bottom rows so a page (web/ar/ar.ts ``decodeFrame``) or the WebXR harness
(client-sdk/ts/browser/xr-harness.js) knows which pose the frame it sees was rendered from."""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Iterable
from http.server import ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np

from openflame.dns.tlscert import spki_sha256_b64
from openflame.testbed import building as bld
from openflame.testbed import web as tweb

#: The code's blocks across a row and the rows it takes at the bottom of a frame.
CODE_BITS, CODE_ROWS = 16, 16


def frame_code(num: int, width: int) -> np.ndarray:
    """``num`` as CODE_BITS blocks across CODE_ROWS rows (RGB), dark 0 / light 1, most significant
    first; the low 4 bits are the number's popcount mod 16, so a misread frame is caught."""
    value = (num << 4) | (bin(num).count("1") % 16)
    row = np.zeros(width, np.uint8)
    bw = width / CODE_BITS
    for b in range(CODE_BITS):
        if value >> (CODE_BITS - 1 - b) & 1:
            row[round(b * bw) : round((b + 1) * bw)] = 255
    return np.repeat(np.repeat(row[None, :, None], CODE_ROWS, 0), 3, 2)


def walk(room: bld.Room, frames: int) -> list[np.ndarray]:
    """Camera-to-building poses (OpenCV axes) of a slow loop in the room, looking east-north-east."""
    out = []
    for i in range(frames):
        a = 2 * math.pi * i / frames
        p = np.array([room.centre[0] + 0.6 * math.cos(a), room.centre[1] + 0.6 * math.sin(a), 1.5 + 0.1 * math.sin(a)])
        out.append(bld.camera_pose(p, 0.3 + 0.25 * math.sin(a)))
    return out


def write_y4m(path: Path, frames: Iterable[np.ndarray], fps: int) -> None:
    """A raw 4:2:0 video (BT.601 studio range, as OpenCV converts) Chromium plays as the camera;
    ``frames`` (RGB, one size) are written as they come."""
    with path.open("wb") as f:
        for i, rgb in enumerate(frames):
            if i == 0:
                h, w = rgb.shape[:2]
                f.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
            f.write(b"FRAME\n" + cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420).tobytes())


def camera_args(video: Path, doh_cert: Path) -> list[str]:
    """Chromium's flags for a page fed by ``video`` (a Y4M walk) as its camera, permission granted,
    trusting the local DoH front's self-signed certificate."""
    return [
        "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
        f"--use-file-for-fake-video-capture={video}",
        f"--ignore-certificate-errors-spki-list={spki_sha256_b64(doh_cert)}",
    ]  # fmt: skip


def serve_site(root: Path) -> ThreadingHTTPServer:
    """A page site (``openflame.testbed.web.site``) served on 127.0.0.1 in a thread; the caller shuts it down."""
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(tweb._Handler, directory=str(root)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd
