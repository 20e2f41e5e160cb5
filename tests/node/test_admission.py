"""Admission control on the node (docs/node-guide.md "Admission"): an upload's decoded
cost is bounded before it is decoded (a JPEG decoded reduced to the size localization uses, with
its intrinsics rescaled, so the pose is the same; a PNG over the decode budget refused), at most
``max_inflight`` localizations run and ``max_queued`` wait, one client holds at most its share,
the rest get 503 with ``Retry-After``; and the Python client honours ``Retry-After``."""

from __future__ import annotations

import asyncio
import io
import json
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from email.utils import format_datetime

import cv2
import httpx
import numpy as np
import pytest
import uvicorn
from PIL import Image

from openflame.common.processes import free_port
from openflame.node.admission import Admission, Busy
from openflame.node.images import ImageError, decode_query
from openflame.protocol.localization import LocalizationRequest
from openflame.testbed import building as bld

SIDE = 1024  # the demo maps' query features: long side 1024 (sift)


def jpeg(rgb: np.ndarray, quality: int = 92) -> bytes:
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def png(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, "PNG")
    return buf.getvalue()


# ----------------------------------------------------------------------------- decoding


def test_a_large_jpeg_is_decoded_reduced_to_the_size_localization_uses():
    rgb = np.random.default_rng(1).integers(0, 255, (3000, 4000, 3), dtype=np.uint8)
    d = decode_query(jpeg(rgb, 80), 12_000_000, 4_194_304, SIDE)
    h, w = d.rgb.shape[:2]
    assert (d.width, d.height) == (4000, 3000) and d.reduced
    assert SIDE <= max(w, h) < 2 * SIDE, (w, h)  # libjpeg's 1/2: 2000 x 1500 (1/4 would be under 1024)
    assert (w, h) == (2000, 1500)
    # Without a feature size (a map that extracts at full size) the same JPEG is over the budget.
    with pytest.raises(ImageError, match="more than this node decodes"):
        decode_query(jpeg(rgb, 80), 12_000_000, 4_194_304, None)
    # A small one is decoded as it is.
    small = decode_query(jpeg(rgb[:768, :1024]), 12_000_000, 4_194_304, SIDE)
    assert small.rgb.shape[:2] == (768, 1024) and not small.reduced


def test_a_decompression_friendly_png_under_the_cap_is_refused_before_decoding():
    """The issue's 35 KB all-black 3464 x 3464 PNG: under the 12 Mpx cap, 36 MB decoded. A PNG
    has no reduced decoding, so its full size counts against the decode budget."""
    data = png(np.zeros((3464, 3464, 3), np.uint8))
    assert len(data) < 100_000
    with pytest.raises(ImageError, match="a PNG decodes at full size"):
        decode_query(data, 12_000_000, 4_194_304, SIDE)
    ok = decode_query(png(np.zeros((1536, 2048, 3), np.uint8)), 12_000_000, 4_194_304, SIDE)
    assert ok.rgb.shape == (1536, 2048, 3) and not ok.reduced  # 3.1 Mpx: under the budget, decoded


def test_a_reduced_decode_gives_the_pose_of_the_full_size_photo(demo_maps, building):
    """A view of the lab rendered, upscaled 5x (2560 x 1920) and sent with the 5x intrinsics:
    decoded at 1/2 (1280 x 960), the intrinsics rescaled; the pose matches the ground truth as the
    512 x 384 original's does. Sent with the original's intrinsics unscaled it is refused."""
    from openflame.node.bundle import MapBundle
    from openflame.node.config import NodeSettings
    from openflame.node.localizer import Localizer, RequestError

    lab = building.rooms[0]
    loc = Localizer(MapBundle(demo_maps[lab.name]), NodeSettings())
    assert loc.decode_side() == SIDE
    T_B_C = bld.camera_pose(np.array([*lab.centre, 1.5]), 0.3)
    gt = np.linalg.inv(lab.T_B_M) @ T_B_C
    view = building.render(T_B_C)
    errs = {}
    for k in (1, 5):
        img = cv2.resize(view, (bld.W * k, bld.H * k), interpolation=cv2.INTER_CUBIC) if k > 1 else view
        d = decode_query(jpeg(img, 95), 12_000_000, 4_194_304, loc.decode_side())
        assert d.reduced == (k > 1)
        f = bld.FOCAL * k
        req = LocalizationRequest.model_validate({
            "intrinsics": {"model": "PINHOLE", "width": d.width, "height": d.height,
                           "params": [f, f, d.width / 2, d.height / 2]}})  # fmt: skip
        resp = loc.localize(d.rgb, req, None, (d.width, d.height))
        assert resp.status == "ok", resp.message
        p = resp.pose.position
        errs[k] = float(np.linalg.norm(np.array([p.x, p.y, p.z]) - gt[:3, 3]))
        if k > 1:
            wrong = LocalizationRequest.model_validate({
                "intrinsics": {"model": "PINHOLE", "width": bld.W, "height": bld.H,
                               "params": [bld.FOCAL, bld.FOCAL, bld.W / 2, bld.H / 2]}})  # fmt: skip
            with pytest.raises(RequestError, match="width x height"):
                loc.localize(d.rgb, wrong, None, (d.width, d.height))
    assert errs[1] < 0.05 and errs[5] < 0.05, errs


# ----------------------------------------------------------------------------- admission


def test_places_queue_share_and_handover():
    async def go() -> None:
        adm = Admission(inflight=2, queued=2, per_client=2, wait_s=5.0, trim=False)
        assert await adm.enter("a") == 0.0 and await adm.enter("b") == 0.0
        assert adm.running == 2
        waiter = asyncio.create_task(adm.enter("c"))
        await asyncio.sleep(0.01)
        assert not waiter.done() and len(adm.waiting) == 1
        other = asyncio.create_task(adm.enter("a"))  # a's second place: queued
        await asyncio.sleep(0.01)
        with pytest.raises(Busy) as e:  # a's third: over its share
            await adm.enter("a")
        assert e.value.kind == "client_share" and e.value.retry_after_s >= 1
        with pytest.raises(Busy) as e:  # d: the queue is full
            await adm.enter("d")
        assert e.value.kind == "queue_full"
        adm.leave("b", 0.5)  # b's place goes to c, the first in the queue
        assert await asyncio.wait_for(waiter, 1) >= 0.0 and not other.done()
        assert adm.running == 2 and adm.by_client == {"a": 2, "c": 1}
        adm.leave("a", 0.5)
        await asyncio.wait_for(other, 1)
        for k in ("a", "c"):
            adm.leave(k, 0.5)
        assert adm.running == 0 and adm.by_client == {} and not adm.waiting
        assert adm.refused == {"queue_full": 1, "client_share": 1, "wait": 0, "early": 0}
        # a (refused above) and d come back before their Retry-After: refused again, places free or not.
        with pytest.raises(Busy) as e:
            await adm.enter("d")
        assert e.value.kind == "early" and adm.refused["early"] == 1
        adm.not_before["d"] = time.monotonic() - 1  # its Retry-After has passed: admitted
        assert await adm.enter("d") == 0.0
        adm.leave("d", 0.1)

    asyncio.run(go())


def test_a_wait_past_its_limit_and_a_client_that_goes_away_leave_no_trace():
    async def go() -> None:
        adm = Admission(inflight=1, queued=2, per_client=2, wait_s=0.05, trim=False)
        assert adm.not_before == {}
        await adm.enter("a")
        with pytest.raises(Busy) as e:
            await adm.enter("b")
        assert e.value.kind == "wait"
        assert not adm.waiting and "b" not in adm.by_client and "b" in adm.not_before
        adm.wait_s = 10.0
        t = asyncio.create_task(adm.enter("c"))
        await asyncio.sleep(0.01)
        t.cancel()  # the client hung up while queued
        with pytest.raises(asyncio.CancelledError):
            await t
        assert not adm.waiting and "c" not in adm.by_client
        adm.leave("a", 0.1)
        assert adm.running == 0 and adm.by_client == {}

    asyncio.run(go())


def test_the_client_key_is_the_token_or_the_address():
    a = Admission.client_key("Bearer abc", "10.0.0.1")
    assert a.startswith("token:") and "abc" not in a and a == Admission.client_key("bearer abc", "10.0.0.2")
    assert Admission.client_key(None, "10.0.0.1") == "address:10.0.0.1"


# ----------------------------------------------------------------------------- over HTTP



@pytest.fixture(scope="module")
def busy_node(demo_maps, building):
    from openflame.node.config import NodeSettings
    from openflame.node.server import create_app

    lab = building.rooms[0]
    settings = NodeSettings(
        map=demo_maps[lab.name], port=free_port(), service_id="busy-node",
        max_inflight=1, max_queued=2, max_per_client=2, queue_wait_s=60.0,
    )  # fmt: skip
    app = create_app(settings)
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=settings.port, log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{settings.port}"
    for _ in range(200):
        try:
            if httpx.get(url + "/health").status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    view = building.render(bld.camera_pose(np.array([*lab.centre, 1.5]), 0.3))
    big = cv2.resize(view, (bld.W * 5, bld.H * 5), interpolation=cv2.INTER_CUBIC)
    yield url, jpeg(big, 95)
    srv.should_exit = True
    th.join(timeout=10)


def _send(url: str, data: bytes, source: str) -> httpx.Response:
    req = {"intrinsics": {"model": "PINHOLE", "width": bld.W * 5, "height": bld.H * 5,
                          "params": [bld.FOCAL * 5, bld.FOCAL * 5, bld.W * 2.5, bld.H * 2.5]}}  # fmt: skip
    with httpx.Client(transport=httpx.HTTPTransport(local_address=source), timeout=120) as c:
        return c.post(url + "/v1/localize", files={"image": ("q.jpg", data, "image/jpeg")},
                      data={"request": json.dumps(req)})  # fmt: skip


def test_one_client_cannot_take_the_whole_node(busy_node):
    """One place running, two queued, two per client: client A sends four at once and gets two
    answers and two 503s with Retry-After (and a fifth, sent while its places are held, a 503
    before its body is read); client B, from another address, still gets its place."""
    url, data = busy_node
    with ThreadPoolExecutor(6) as ex:
        a = [ex.submit(_send, url, data, "127.0.0.1") for _ in range(4)]
        time.sleep(0.3)  # A's four have arrived (the first is decoding)
        b = ex.submit(_send, url, data, "127.0.0.2")
        time.sleep(0.2)
        # A's fifth while its two places are held: refused before its 1 MB body is read, and the
        # client still reads the 503 (not a reset connection).
        a.append(ex.submit(_send, url, data, "127.0.0.1"))
        got_a, got_b = [f.result() for f in a], b.result()
    codes = sorted(r.status_code for r in got_a)
    assert codes == [200, 200, 503, 503, 503], [(r.status_code, r.text[:200]) for r in got_a]
    busy = [r for r in got_a if r.status_code == 503]
    for r in busy:
        assert r.json()["error"] == "busy" and int(r.headers["retry-after"]) >= 1
    for r in got_a:
        if r.status_code == 200:
            assert r.json()["status"] == "ok"
    # The first one over the share is refused for it; what A sends after that, before the
    # Retry-After it was given has passed, is refused for coming back early (the fifth surely).
    msgs = [r.json()["message"] for r in busy]
    assert all("this client already has 2" in m or "came back early" in m for m in msgs), msgs
    assert any("this client already has 2" in m for m in msgs), msgs
    assert "came back early" in got_a[4].json()["message"], got_a[4].text
    assert got_b.status_code == 200 and got_b.json()["status"] == "ok", got_b.text[:300]
    adm = httpx.get(url + "/health").json()["admission"]
    assert adm["running"] == 0 and adm["waiting"] == 0, adm
    assert adm["refused"]["client_share"] + adm["refused"]["early"] == 3 and adm["refused"]["early"] >= 1, adm


# ----------------------------------------------------------------------------- the Python client


def test_the_fan_out_honours_retry_after():
    from openflame.client.fanout import Backoff, Frame, Target, fan_out, parse_retry_after
    from openflame.testbed.peers import HttpServer

    hits: list[float] = []

    def busy(handler, _body):
        hits.append(time.monotonic())
        body = b'{"error":"busy","message":"the node is busy"}'
        handler.send_response(503)
        handler.send_header("Content-Type", "application/json")
        handler.send_header("Retry-After", "2")
        handler.send_header("Content-Length", str(len(body)))
        handler.end_headers()
        handler.wfile.write(body)

    srv = HttpServer({("POST", "/v1/localize"): busy})
    frame = Frame(jpeg(np.zeros((48, 64, 3), np.uint8)), None, np.eye(4), 1.0)
    now = [100.0]
    backoff = Backoff(clock=lambda: now[0])
    target = [Target("busy-svc", srv.url)]

    async def go():
        async with httpx.AsyncClient() as http:
            first = await fan_out(http, frame, target, timeout_s=5, backoff=backoff)
            second = await fan_out(http, frame, target, timeout_s=5, backoff=backoff)
            now[0] += 2.5  # past the Retry-After
            third = await fan_out(http, frame, target, timeout_s=5, backoff=backoff)
        return first[0], second[0], third[0]

    try:
        first, second, third = asyncio.run(go())
    finally:
        srv.close()
    assert first.retry_after_s == 2 and "HTTP 503" in first.error
    assert second.retry_after_s is not None and math.isclose(second.retry_after_s, 2.0) and second.elapsed_ms == 0
    assert "not sent" in second.error
    assert len(hits) == 2  # the first and the third reached the node; the second was held back
    assert third.retry_after_s == 2
    # RFC 9110's two forms, and what is not one.
    assert parse_retry_after("7") == 7
    when = datetime.now(UTC) + timedelta(seconds=30)
    assert 28 <= parse_retry_after(format_datetime(when, usegmt=True)) <= 30
    assert parse_retry_after("soon") is None and parse_retry_after("-3") is None
    assert parse_retry_after("99999") == 300.0


def test_the_remembered_retry_afters_are_bounded():
    from openflame.node import admission as am

    async def go() -> None:
        adm = Admission(inflight=1, queued=0, per_client=1, wait_s=1.0, trim=False)
        await adm.enter("holder")
        for i in range(am.MAX_REMEMBERED + 10):
            with pytest.raises(Busy):
                await adm.enter(f"c{i}")
        assert len(adm.not_before) <= am.MAX_REMEMBERED
        adm.leave("holder", 0.1)

    asyncio.run(go())
