"""What several node tests share: a node app on a stub localizer with a token issuer (the
waypoint, scan, token and landmark tests), a well-formed localization request, the queries the
place-gate tests ask, and a ``openflame node serve`` process."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import httpx
import numpy as np
from fastapi.testclient import TestClient
from PIL import Image

from openflame.node.config import NodeSettings
from openflame.node.images import read_image
from openflame.node.server import create_app
from openflame.protocol.access import issue_token
from openflame.protocol.keys import SigningKey
from openflame.protocol.pose import RigidPose, map_pose_to_geopose
from openflame.testbed import living
from openflame.testbed.federation import ANCHOR

from .conftest import guess_intrinsics
from .scenes import K

ISSUER = "https://id.lab.example"
KEY = SigningKey.generate()
OTHER = SigningKey.generate()


class StubLocalizer:
    """A localizer with a bundle's waypoint-relevant parts (frame, anchor, points, path)."""

    calibration = None

    def __init__(self, path: Path, anchor=ANCHOR) -> None:
        meta = SimpleNamespace(frame_id="lab-scan", geo_anchor=anchor, metric_scale=True)
        xyz = np.array([[0, 0, 0], [4, 3, 2.5]], float)
        self.bundle = SimpleNamespace(meta=meta, xyz=xyz, path=path)

    def confidence_method(self) -> str:
        return "inlier-logistic"


def make(tmp_path: Path, **kw) -> TestClient:
    """The node app (service ``lab``) on a :class:`StubLocalizer`, trusting tokens of ``KEY`` from ``ISSUER``."""
    kw.setdefault("access", {"issuer_keys": [KEY.public_key.public_hex], "issuer": ISSUER})
    s = NodeSettings(service_id="lab", web={"enabled": False}, **kw)
    return TestClient(create_app(s, localizer=StubLocalizer(tmp_path / "map")))  # type: ignore[arg-type]


def bearer(scope: str | None = "waypoints:write", key: SigningKey = KEY, aud: str = "lab") -> dict[str, str]:
    return {"Authorization": f"Bearer {issue_token(key, aud, issuer=ISSUER, scope=scope)}"}


WP = {"name": "Fire exit", "tags": ["exit", "safety"], "position": {"x": 1.0, "y": 2.0, "z": 0.5}}


def jpeg_size(data: bytes) -> tuple[int, int]:
    return Image.open(io.BytesIO(data)).size


def good_request(data: bytes, **kw):
    """A localization request's fields for the JPEG ``data``: guessed intrinsics, an id, a timestamp."""
    w, h = jpeg_size(data)
    return {"intrinsics": guess_intrinsics(w, h), "request_id": "r1", "timestamp": 12.5, **kw}


def queries(fed):
    """(scene, name, rgb, intrinsics) of every query: held-out sacre photos, room views, other places."""
    out = [("sacre", p.name, read_image(p), None) for p in fed.sacre_queries]
    out += [("room", v.name, v.image, K) for v in fed.room_queries]
    out += [("other", p.name, read_image(p), None) for p in fed.other_queries]
    return [(s, n, rgb, k or guess_intrinsics(rgb.shape[1], rgb.shape[0])) for s, n, rgb, k in out]


def wait_for(pred, timeout: float, what: str, every: float = 0.2):
    end = time.time() + timeout
    while time.time() < end:
        try:
            v = pred()
            if v:
                return v
        except (httpx.HTTPError, OSError, ValueError, KeyError):
            pass
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class NodeProcess:
    """``openflame node serve --config CONFIG`` as a process (the config names its port)."""

    def __init__(self, config: Path, port: int) -> None:
        self.url = f"http://127.0.0.1:{port}"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "openflame.cli", "node", "serve", "--config", str(config)],
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )

    def health(self) -> dict:
        return httpx.get(self.url + "/health", timeout=5).json()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # uvicorn's clean shutdown: the lifespan deregisters
            return self.proc.wait(30)
        return self.proc.returncode


# ---------------------------------------------------------------- the scan and geo-registration tests

#: OpenGL camera axes from OpenCV's (x right, y up, z back against y down, z forward).
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def jpeg(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    return buf.tobytes()


def frame_header(T_world_cv: np.ndarray, flip: bool = False) -> str:
    """What the scan page sends: the camera-to-world pose with OpenGL camera axes, row-major."""
    from . import capture_apps as ca

    T = T_world_cv if flip else T_world_cv @ GL_FROM_CV
    return json.dumps({"transform_matrix": T.tolist(), "fl_x": ca.F, "fl_y": ca.F, "cx": ca.CX, "cy": ca.CY,
                       "w": ca.W, "h": ca.H, "t": 0.0})  # fmt: skip


def lab_geo(p_B: np.ndarray) -> tuple[float, float, float]:
    """Where a point of the living building (its frame B) is on the Earth under the testbed's anchor."""
    g = map_pose_to_geopose(RigidPose(np.eye(3), np.asarray(p_B, float)), ANCHOR).position
    return g.lat, g.lon, g.h


def lab_points() -> tuple[np.ndarray, np.ndarray]:
    """Five corners of the living lab, in the building's frame and in the lab map's."""
    b = living.building()
    room = living.lab(b)
    corners_B = np.array([[room.x0, room.y0, 0.0], [room.x1, room.y0, 0.3], [room.x1, room.y1, 2.5],
                          [room.x0, room.y1, 1.0], [room.door_x, room.y0, 2.0]])  # fmt: skip
    T_M_B = np.linalg.inv(room.T_B_M)
    return corners_B, corners_B @ T_M_B[:3, :3].T + T_M_B[:3, 3]
