"""Fan-out against real local HTTP servers: multipart request, concurrency, per-request deadline."""

from __future__ import annotations

import asyncio
import json
import threading
import time

import httpx
import numpy as np
import pytest

from openflame.client.fanout import Frame, Target, fan_out
from openflame.protocol.localization import GpsFix, Intrinsics, LocalizationRequest, LocalizationResponse
from openflame.protocol.pose import RigidPose
from openflame.testbed.peers import HttpServer, form_parts

RELEASE = threading.Event()


def _answer(service_id: str, status: str = "ok", http: int = 200):
    def route(handler, body):
        parts = form_parts(handler, body)
        req = LocalizationRequest.model_validate_json(parts["request"])  # protocol-valid or 500
        assert parts["image"] == b"\xff\xd8fake-jpeg"
        if status == "ok":
            resp = LocalizationResponse(
                status="ok",
                service_id=service_id,
                request_id=req.request_id,
                timestamp=req.timestamp,
                pose=RigidPose(np.eye(3), np.array([1.0, 2.0, 3.0])).to_wire(f"{service_id}-map"),
                confidence={"value": 0.9, "method": "inlier-calibrated"},
            )
        else:
            resp = LocalizationResponse(status=status, service_id=service_id, message="no")
        return http, "application/json", resp.model_dump_json(exclude_none=True).encode()

    return route


def _hang(handler, body):
    RELEASE.wait(30)
    return 200, "application/json", b"{}"


@pytest.fixture(scope="module")
def server():
    s = HttpServer(
        {
            ("POST", "/good/v1/localize"): _answer("good"),
            ("POST", "/ooc/v1/localize"): _answer("ooc", "out_of_coverage"),
            ("POST", "/auth/v1/localize"): _answer("auth", "unauthorized", 401),
            ("POST", "/hang/v1/localize"): _hang,
            ("POST", "/junk/v1/localize"): lambda h, b: (200, "application/json", b'{"status": "ok"}'),
            ("POST", "/boom/v1/localize"): lambda h, b: (503, "text/plain", b"down"),
        }
    )
    yield s
    RELEASE.set()
    s.close()


def _frame() -> Frame:
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    intr = Intrinsics(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    return Frame(b"\xff\xd8fake-jpeg", intr, T, 12.5, gps=GpsFix(lat=40.4433, lon=-79.9436, accuracy_m=8.0))


def test_fan_out_answers_within_the_deadline_whatever_a_hanging_service_does(server) -> None:
    names = ["good", "ooc", "auth", "hang", "junk", "boom"]
    targets = [Target(n, f"{server.url}/{n}/") for n in names]

    async def go():
        async with httpx.AsyncClient() as http:
            t0 = time.perf_counter()
            out = await fan_out(http, _frame(), targets, timeout_s=1.0, concurrency=3)
            return out, time.perf_counter() - t0

    replies, elapsed = asyncio.run(go())
    # The hanging service costs its 1 s deadline, not its 30 s (wide margin: CI machines are noisy).
    assert elapsed < 10.0
    by = {r.service_id: r for r in replies}
    assert [r.service_id for r in replies] == names
    assert by["good"].ok
    pose = RigidPose.from_wire(by["good"].response.pose)
    np.testing.assert_allclose(pose.t, [1.0, 2.0, 3.0])  # the pose the node answered, parsed
    assert by["good"].response.request_id.startswith("good-")
    assert by["ooc"].response.status == "out_of_coverage" and not by["ooc"].ok
    assert by["auth"].response.status == "unauthorized"
    assert "timeout" in by["hang"].error
    assert "invalid answer" in by["junk"].error
    assert "HTTP 503" in by["boom"].error


def test_fan_out_refuses_a_bad_cap() -> None:
    async def go():
        async with httpx.AsyncClient() as http:
            await fan_out(http, _frame(), [], concurrency=0)

    with pytest.raises(ValueError, match="concurrency"):
        asyncio.run(go())


def test_request_part_is_protocol_json(server) -> None:
    got = {}

    def capture(handler, body):
        got.update(form_parts(handler, body))
        return _answer("cap")(handler, body)

    server.routes[("POST", "/cap/v1/localize")] = capture

    async def go():
        async with httpx.AsyncClient() as http:
            return await fan_out(http, _frame(), [Target("cap", f"{server.url}/cap", token="tok")])

    (r,) = asyncio.run(go())
    assert r.ok
    req = json.loads(got["request"])
    assert "gps" not in req  # the fix stays on the device unless the app opts in

    async def shared():
        async with httpx.AsyncClient() as http:
            return await fan_out(http, _frame(), [Target("cap", f"{server.url}/cap")], share_gps=True)

    assert asyncio.run(shared())[0].ok and json.loads(got["request"])["gps"]["lat"] == 40.4433
    assert req["intrinsics"]["model"] == "PINHOLE" and req["timestamp"] == 12.5
    # Only what the node uses leaves the device: no VIO pose, and no GPS fix unless asked.
    assert "vio_prior" not in req and "gps" not in req
    assert any("/cap/v1/localize" in h for h in server.hits)
