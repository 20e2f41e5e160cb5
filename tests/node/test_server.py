"""The localization server over real HTTP (uvicorn on a local port): good and bad input."""

from __future__ import annotations

import io
import json
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
import uvicorn
from PIL import Image

from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.protocol.localization import LocalizationResponse

from .conftest import SACRE, SHARED, guess_intrinsics, need


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(sacre_map):
    settings = NodeSettings(
        map=sacre_map, port=_free_port(), estimate_focal_length=True, max_pixels=30_000_000, service_id="test-node"
    )
    app = create_app(settings)
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=settings.port, log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{settings.port}"
    for _ in range(100):
        try:
            if httpx.get(url + "/health").status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    yield url
    srv.should_exit = True
    th.join(timeout=10)


def post(url, image: bytes, request: dict | str, name="q.jpg"):
    body = request if isinstance(request, str) else json.dumps(request)
    return httpx.post(
        url + "/v1/localize", files={"image": (name, image, "image/jpeg"), "request": (None, body)}, timeout=120
    )


def jpeg_size(data: bytes):
    return Image.open(io.BytesIO(data)).size


QUERY = SACRE / "mapping" / "17295357_9106075285.jpg"


def good_request(data: bytes, **kw):
    w, h = jpeg_size(data)
    return {"intrinsics": guess_intrinsics(w, h), "request_id": "r1", "timestamp": 12.5, **kw}


def test_good_request_localizes_with_protocol_answer(server):
    data = need(QUERY).read_bytes()
    r = post(server, data, good_request(data, camera_axes="opengl"))
    assert r.status_code == 200
    resp = LocalizationResponse.model_validate(r.json())
    assert resp.status == "ok" and resp.pose.camera_axes == "opengl" and resp.pose.convention == "camera_to_map"
    assert resp.request_id == "r1" and resp.timestamp == 12.5 and resp.service_id == "test-node"
    assert resp.confidence.method == "inlier-logistic" and 0 <= resp.confidence.value <= 1
    assert resp.inliers.num_inliers >= 30
    assert {"decode", "features", "matching", "pose", "total"} <= set(resp.timings_ms)
    assert resp.geopose is None  # this map is not geo-registered


@pytest.mark.parametrize(
    "case",
    [
        "not_an_image",
        "truncated_jpeg",
        "huge_image",
        "wrong_size_intrinsics",
        "bad_param_count",
        "bad_json",
        "missing_request",
        "other_place",
    ],
)
def test_bad_input_gets_a_clear_answer_and_the_server_keeps_serving(server, case):
    data = need(QUERY).read_bytes()
    if case == "not_an_image":
        r = post(server, b"this is not an image at all", good_request(data))
        assert r.status_code == 422 and "not a JPEG or PNG" in r.json()["detail"]
    elif case == "truncated_jpeg":
        r = post(server, data[: len(data) // 2], good_request(data))
        assert r.status_code == 422 and "cannot be decoded" in r.json()["detail"]
    elif case == "huge_image":
        buf = io.BytesIO()
        Image.fromarray(np.zeros((10_000, 10_000), np.uint8)).save(buf, "JPEG", quality=50)
        big = buf.getvalue()
        r = post(server, big, {"intrinsics": guess_intrinsics(10_000, 10_000)})
        assert r.status_code == 413 and "100000000 pixels" in r.json()["detail"]
    elif case == "wrong_size_intrinsics":
        req = good_request(data)
        req["intrinsics"]["width"] += 100
        r = post(server, data, req)
        assert r.status_code == 422 and "request.intrinsics" in r.json()["detail"]
    elif case == "bad_param_count":
        req = good_request(data)
        req["intrinsics"]["params"] = [500.0]
        r = post(server, data, req)
        assert r.status_code == 422 and "intrinsics" in r.json()["detail"]
    elif case == "bad_json":
        r = post(server, data, "{not json")
        assert r.status_code == 422 and "request" in r.json()["detail"]
    elif case == "missing_request":
        r = httpx.post(server + "/v1/localize", files={"image": ("q.jpg", data, "image/jpeg")}, timeout=60)
        assert r.status_code == 422 and "request" in r.json()["detail"]
    elif case == "other_place":
        other = need(SHARED / "data" / "image_pair" / "DSC_0410.JPG").read_bytes()
        r = post(server, other, good_request(other))
        assert r.status_code == 200
        resp = LocalizationResponse.model_validate(r.json())
        assert resp.status in ("out_of_coverage", "failed") and resp.pose is None and resp.message
    # The server still answers a good request after each bad one.
    assert httpx.get(server + "/health").json()["status"] == "ok"


def test_oversize_upload_is_refused_before_reading(sacre_map):
    app = create_app(NodeSettings(map=sacre_map, max_image_bytes=100_000))
    from fastapi.testclient import TestClient

    data = need(QUERY).read_bytes()
    assert len(data) > 100_000 + 65536
    r = TestClient(app).post(
        "/v1/localize",
        files={"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(good_request(data)))},
    )
    assert r.status_code == 413 and "exceeds the limit" in r.json()["detail"]


def test_concurrent_requests_and_metrics(server):
    data = need(QUERY).read_bytes()
    with ThreadPoolExecutor(4) as ex:
        results = list(ex.map(lambda _: post(server, data, good_request(data)), range(4)))
    poses = [r.json()["pose"]["position"] for r in results]
    assert all(r.json()["status"] == "ok" for r in results)
    # Same input, fixed RANSAC seed: concurrent answers agree.
    assert all(np.allclose(list(p.values()), list(poses[0].values())) for p in poses)
    m = httpx.get(server + "/metrics").text
    assert 'openflame_localize_requests_total{status="ok"}' in m and "openflame_localize_seconds_bucket" in m
