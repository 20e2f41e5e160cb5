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

from openflame.common.processes import free_port
from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.protocol.localization import LocalizationRequest, LocalizationResponse

from .conftest import SACRE, SHARED, guess_intrinsics, need
from .helpers import good_request


@pytest.fixture(scope="module")
def server(sacre_map):
    # One client sends four at once below (test_concurrent_requests_and_metrics): admission
    # control's per-client share (tests/node/test_admission.py) is set to let it.
    settings = NodeSettings(
        map=sacre_map, port=free_port(), estimate_focal_length=True, max_pixels=30_000_000, service_id="test-node",
        max_queued=4, max_per_client=4,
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


QUERY = SACRE / "mapping" / "17295357_9106075285.jpg"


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
        assert r.status_code == 422 and "not a JPEG or PNG" in r.json()["message"]
    elif case == "truncated_jpeg":
        r = post(server, data[: len(data) // 2], good_request(data))
        assert r.status_code == 422 and "cannot be decoded" in r.json()["message"]
    elif case == "huge_image":
        buf = io.BytesIO()
        Image.fromarray(np.zeros((10_000, 10_000), np.uint8)).save(buf, "JPEG", quality=50)
        big = buf.getvalue()
        r = post(server, big, {"intrinsics": guess_intrinsics(10_000, 10_000)})
        assert r.status_code == 413 and "100000000 pixels" in r.json()["message"]
    elif case == "wrong_size_intrinsics":
        req = good_request(data)
        req["intrinsics"]["width"] += 100
        r = post(server, data, req)
        assert r.status_code == 422 and "request.intrinsics" in r.json()["message"]
    elif case == "bad_param_count":
        req = good_request(data)
        req["intrinsics"]["params"] = [500.0]
        r = post(server, data, req)
        assert r.status_code == 422 and "intrinsics" in r.json()["message"]
    elif case == "bad_json":
        r = post(server, data, "{not json")
        assert r.status_code == 422 and "request" in r.json()["message"]
    elif case == "missing_request":
        r = httpx.post(server + "/v1/localize", files={"image": ("q.jpg", data, "image/jpeg")}, timeout=60)
        assert r.status_code == 422 and "request" in r.json()["message"]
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
    assert r.status_code == 413 and "exceeds the limit" in r.json()["message"]
    assert r.json()["error"] == "too_large"


def test_chunked_upload_over_the_limit_is_cut_before_it_is_spooled(sacre_map):
    """No Content-Length (chunked transfer): the attacker's way round a length check. The body is
    refused once the bytes received pass the limit, and the rest of the stream is never read."""
    from fastapi.testclient import TestClient

    app = create_app(NodeSettings(map=sacre_map, max_image_bytes=100_000))
    sent = 0
    boundary = "x" * 16

    def body():
        nonlocal sent
        head = f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="q.jpg"\r\n\r\n'
        yield head.encode()
        for _ in range(2000):  # 2000 x 64 KiB = 125 MiB if it were all read
            sent += 65536
            yield b"\xff" * 65536

    r = TestClient(app).post(
        "/v1/localize", content=body(), headers={"content-type": f"multipart/form-data; boundary={boundary}"}
    )
    assert r.status_code == 413 and r.json()["error"] == "too_large", r.text
    assert "100000" in r.json()["message"] or "165536" in r.json()["message"]
    metrics = TestClient(app).get("/metrics").text
    assert "openflame_pipeline_runs_total 0.0" in metrics


def test_errors_have_the_registry_shape_and_the_openapi_says_so(sacre_map, tmp_path):
    """One error type for both servers: ErrorOut, in the answers and in the OpenAPI documents."""
    from fastapi.testclient import TestClient

    from openflame.protocol.api import ErrorOut
    from openflame.registry.api import create_app as create_registry
    from openflame.registry.settings import RegistrySettings

    client = TestClient(create_app(NodeSettings(map=sacre_map)))
    for r in (client.get("/no/such/route"), client.get("/v1/localize"), client.post("/v1/localize", content=b"x")):
        assert r.status_code in (400, 404, 405, 422), r.text
        ErrorOut.model_validate(r.json())
    doc = client.get("/openapi.json").json()
    registry = TestClient(
        create_registry(RegistrySettings(data_dir=tmp_path / "registry", apex="vps.test.openflame.example"))
    )
    registry_doc = registry.get("/openapi.json").json()
    assert doc["components"]["schemas"]["ErrorOut"] == registry_doc["components"]["schemas"]["ErrorOut"]
    assert set(doc["components"]["schemas"]["ErrorOut"]["properties"]) == set(ErrorOut.model_fields)
    ErrorOut.model_validate(registry.get("/no/such/route").json())
    for path, ops in registry_doc["paths"].items():
        for method, op in ops.items():
            for code, answer in op["responses"].items():
                if code[0] in "45":
                    schema = answer["content"]["application/json"]["schema"]
                    assert schema == {"$ref": "#/components/schemas/ErrorOut"}, (method, path, code)
    post = doc["paths"]["/v1/localize"]["post"]["responses"]
    for code in ("400", "413", "422"):
        assert post[code]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorOut"}
    assert "HTTPValidationError" not in doc["components"]["schemas"]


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


def test_a_gps_fix_far_from_the_coverage_is_answered_before_any_image_work(sacre_map, tmp_path):
    """The request's optional fix has one use at the node: a request from elsewhere gets
    out_of_coverage at once (no decode, no pipeline run); a fix near the coverage, or none,
    is localized as before."""
    from fastapi.testclient import TestClient

    square = [[[2.3430, 48.8860], [2.3440, 48.8860], [2.3440, 48.8870], [2.3430, 48.8870], [2.3430, 48.8860]]]
    coverage = {"geometry": {"type": "Polygon", "coordinates": square}}
    app = create_app(NodeSettings(map=sacre_map, service_id="test-node", registration={"coverage": coverage}))
    client = TestClient(app)
    data = need(QUERY).read_bytes()

    def localize(gps):
        req = good_request(data, **({"gps": gps} if gps else {}))
        files = {"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(req))}
        return LocalizationResponse.model_validate(client.post("/v1/localize", files=files).json())

    far_fix = {"lat": 48.8566, "lon": 2.3522, "accuracy_m": 30}
    far = localize(far_fix)  # 3.4 km south, a 115 m circle
    assert far.status == "out_of_coverage" and far.message.startswith("gps: the fix is")
    assert "decode" not in (far.timings_ms or {}) and far.request_id == "r1"
    runs = [ln for ln in client.get("/metrics").text.splitlines() if ln.startswith("openflame_pipeline_runs_total")]
    assert runs == ["openflame_pipeline_runs_total 0.0"]
    # 60 m east of the square with a 20 m accuracy: inside 3 x 20 + 25 m, so the image is tried.
    near = localize({"lat": 48.8865, "lon": 2.3448, "accuracy_m": 20})
    assert near.status == "ok", near.message
    assert localize(None).status == "ok"
    # The check is the node's to turn off.
    off = create_app(NodeSettings(map=sacre_map, registration={"coverage": coverage}, gps_check=False))
    assert off.state.localizer.gps_outside(LocalizationRequest.model_validate(good_request(data, gps=far_fix))) is None


def test_the_pixel_cap_counts_bit_depth_and_channels(sacre_map):
    """A small 16-bit PNG whose pixel count passes a plain cap decodes to twice the bytes of an
    8-bit one: the cap counts it as such, read from the header, before decoding."""
    import cv2
    from fastapi.testclient import TestClient

    client = TestClient(create_app(NodeSettings(map=sacre_map, max_pixels=1_000_000)))
    w, h = 1000, 800  # 0.8 Mpx: under the cap at 8 bits, over it (1.6 M 8-bit RGB pixels) at 16

    def send(arr):
        data = cv2.imencode(".png", arr)[1].tobytes()
        req = {"intrinsics": guess_intrinsics(w, h)}
        files = {"image": ("q.png", data, "image/png"), "request": (None, json.dumps(req))}
        return len(data), client.post("/v1/localize", files=files)

    size16, deep = send(np.full((h, w, 3), 40000, np.uint16))
    assert size16 < 50_000  # what the attacker uploads is small
    assert deep.status_code == 413 and deep.json()["error"] == "too_large"
    assert "3 x 16 bits" in deep.json()["message"] and "500000 at this depth" in deep.json()["message"]
    _, rgba = send(np.full((h, w, 4), 200, np.uint8))  # 4 bytes a pixel: 1.07 M, over
    assert rgba.status_code == 413
    _, plain = send(np.full((h, w, 3), 200, np.uint8))  # the same size at 8 bits is decoded
    assert plain.status_code == 200 and plain.json()["status"] in ("out_of_coverage", "failed")


def test_no_intrinsics_and_a_confidence_floor(sacre_map):
    """A photo without EXIF is sent without intrinsics and localizes (the node estimates the focal
    length); below the node's confidence floor the same pose comes back 'uncertain', not 'ok'."""
    from fastapi.testclient import TestClient

    data = need(QUERY).read_bytes()

    def send(settings: NodeSettings) -> LocalizationResponse:
        files = {"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps({"request_id": "r"}))}
        r = TestClient(create_app(settings)).post("/v1/localize", files=files)
        return LocalizationResponse.model_validate(r.json())

    ok = send(NodeSettings(map=sacre_map))
    assert ok.status == "ok" and 0.5 <= ok.confidence.value < 1.0, ok
    floor = NodeSettings(map=sacre_map, min_confidence=float(np.nextafter(ok.confidence.value, 2.0)))
    unsure = send(floor)
    assert unsure.status == "uncertain" and unsure.pose == ok.pose and "below this node's floor" in unsure.message


def test_a_real_chunked_upload_is_cut_on_the_wire(server):
    """The attack as it comes: a socket, Transfer-Encoding: chunked, no Content-Length, 1 MiB
    chunks without end. The node answers 413 once it has read past its limit (8 MiB + framing)
    and stops reading: the answer arrives long before the 64 MiB the attacker would send."""
    host, port = server.removeprefix("http://").split(":")
    boundary = "b" * 16
    head = (
        f"POST /v1/localize HTTP/1.1\r\nHost: {host}\r\nTransfer-Encoding: chunked\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\n\r\n"
    ).encode()
    part = f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="q.jpg"\r\n\r\n'.encode()
    chunk = b"\xff" * (1 << 20)
    sent = 0
    answer = b""
    with socket.create_connection((host, int(port)), timeout=30) as s:
        s.sendall(head + f"{len(part):x}\r\n".encode() + part + b"\r\n")
        s.settimeout(0.05)
        for _ in range(64):
            try:
                s.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
                sent += len(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
            try:
                answer += s.recv(65536)
            except TimeoutError:
                continue
            if answer:
                break
        s.settimeout(10)
        while b"too_large" not in answer:  # the headers, then the ErrorOut body
            data = s.recv(65536)
            if not data:
                break
            answer += data
    assert answer.startswith(b"HTTP/1.1 413") and b'"error":"too_large"' in answer, answer[:300]
    assert sent < 32 << 20, f"the node kept reading: {sent >> 20} MiB sent before its answer"
    assert httpx.get(server + "/health").json()["status"] == "ok"


def test_an_unconfigured_node_accepts_what_its_manifest_promises_and_no_more(sacre_map):
    """Finding 17.10: the node's default max_pixels was twice the manifest's default, so a client
    that trusted the manifest and an attacker who did not got different limits. One default now:
    an image one row over the manifest's default cap is refused by a node left at its defaults."""
    import cv2
    from fastapi.testclient import TestClient

    from openflame.protocol.manifest import Capabilities

    caps, node = Capabilities(apis=["openflame-localize/1"]), NodeSettings()
    assert (node.max_pixels, node.max_image_bytes) == (caps.max_pixels, caps.max_image_bytes)
    w = 4000
    h = caps.max_pixels // w + 1  # one row over the cap
    data = cv2.imencode(".jpg", np.full((h, w, 3), 90, np.uint8))[1].tobytes()
    assert len(data) < caps.max_image_bytes  # small on the wire
    client = TestClient(create_app(NodeSettings(map=sacre_map)))
    req = {"intrinsics": guess_intrinsics(w, h)}
    r = client.post("/v1/localize", files={"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(req))})
    assert r.status_code == 413 and r.json()["error"] == "too_large", r.text
    assert str(caps.max_pixels) in r.json()["message"]
