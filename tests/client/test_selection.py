"""Selection that never gets stuck: usable services only, ageing trust, one wrong answer trimmed.

The session test replays a failure the demo once had (docs/decisions.md): two services are scored and then stop
answering (one fails, one leaves the discovery), and a third answers well after one bad first
answer. The nodes answer over HTTP through httpx (a mock transport: the session's own fan-out
code runs); the discoverer is a stand-in that returns the services in range at each fix.
"""

from __future__ import annotations

import asyncio
import re

import httpx
import numpy as np

from openflame.client.discovery import DiscoveredService, DiscoveryResult, Dropped
from openflame.client.fanout import Frame
from openflame.client.policy import Policy
from openflame.client.selector import QuarantineRule, Selector
from openflame.client.session import Session
from openflame.protocol import dnssd
from openflame.protocol.geometry import Sim3, so3_exp
from openflame.protocol.localization import GpsFix, Intrinsics, LocalizationResponse
from openflame.protocol.pose import RigidPose
from openflame.testbed.simulator import Federation as SimFederation
from openflame.testbed.simulator import random_rotation

from .helpers import APEX, LAT, LON, room_polygon, service_manifest

INTR = Intrinsics(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])


def _noisy(rng: np.random.Generator, T: np.ndarray, st: float = 0.02, sr_deg: float = 0.5) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ so3_exp(rng.normal(scale=np.radians(sr_deg), size=3))
    out[:3, 3] += rng.normal(scale=st, size=3)
    return out


class _Discoverer:
    """Returns the services the test says are in range for the current fix."""

    def __init__(self, services: dict[str, DiscoveredService]) -> None:
        self.services = services
        self.in_range: set[str] = set(services)

    async def discover(self, lat: float, lon: float, radius: float, policy: Policy) -> DiscoveryResult:
        out = DiscoveryResult()
        for sid, svc in self.services.items():
            if sid in self.in_range:
                out.services.append(svc)
            else:
                out.dropped.append(Dropped(sid, APEX, "out_of_range", "coverage does not meet the error circle"))
        return out


def test_a_new_service_is_selected_within_three_cycles_of_its_first_good_answer() -> None:
    rng = np.random.default_rng(12)
    sim = SimFederation(np.random.default_rng(5), n_rooms=1)
    poses, _ = sim.walk([(0, 24)])
    vio = sim.vio(poses)
    frames = {sid: Sim3(random_rotation(rng), rng.normal(size=3) * 3) for sid in ("lab", "museum", "office")}
    services = {}
    for i, sid in enumerate(frames):
        m = service_manifest(sid, f"{sid}.example.test", room_polygon(-79.94380 + 0.0001 * i))
        inst = dnssd.ServiceInstance(sid, m.endpoint.host, 443, f"https://reg.example/{sid}", "0" * 64, 1)
        services[sid] = DiscoveredService(sid, APEX, inst, m, "0" * 64, "dns")
    disc = _Discoverer(services)
    FAIL_FROM, DEPART_AT, BAD_AT = 6, 7, 8  # lab fails from cycle 6, museum leaves at 7, office's bad answer

    def answer(sid: str, k: int) -> LocalizationResponse:
        cycle = k + 1
        status_ok = {
            "lab": cycle < FAIL_FROM,
            "museum": True,
            "office": cycle >= BAD_AT,
        }[sid]
        if not status_ok:
            return LocalizationResponse(status="failed", service_id=sid, message="too few inliers")
        C = _noisy(np.random.default_rng([k, len(sid)]), frames[sid].apply_pose(vio[k]))
        conf = 0.95
        if sid == "office" and cycle == BAD_AT:  # one wrong answer, honestly low confidence
            C[:3, 3] += np.array([2.0, -1.5, 0.5])
            conf = 0.19
        return LocalizationResponse(
            status="ok", service_id=sid, pose=RigidPose(C[:3, :3], C[:3, 3]).to_wire(f"{sid}-map"),
            confidence={"value": conf, "method": "sim"},
        )  # fmt: skip

    def handler(request: httpx.Request) -> httpx.Response:
        sid = request.url.host.split(".")[1]  # vps.<sid>.example.test
        k = int(re.search(rb"frame-(\d+)", request.content).group(1))
        return httpx.Response(200, content=answer(sid, k).model_dump_json(exclude_none=True).encode())

    state = {"k": -1}

    async def next_frame() -> Frame:
        state["k"] += 1
        k = state["k"]
        if k + 1 >= DEPART_AT:  # the device walks on: the museum is no longer in range
            disc.in_range = {"lab", "office"}
        # A fix that moves enough to rediscover every cycle.
        fix = GpsFix(lat=LAT + 0.001 * k, lon=LON, accuracy_m=10)
        return Frame(f"frame-{k}".encode(), INTR, vio[k], float(k), gps=fix)

    async def go():
        async with httpx.AsyncClient(transport=httpx.MockTransport(handler)) as http:
            s = Session(disc, http, next_frame, policy=Policy(max_services_per_cycle=3), period_s=0.0)  # type: ignore[arg-type]
            return s, [await s.step() for _ in range(14)]

    s, reports = asyncio.run(go())
    selected = [r.selected for r in reports]
    assert selected[2] in ("lab", "museum")  # both were scored, one selected at cycle 3
    assert s.selector.score("museum").status == "ok" or s.selector.score("museum").frames == 0
    first_good = BAD_AT + 1
    # Selected within 3 cycles of its first good answer (cycles first_good .. first_good + 2).
    assert "office" in selected[first_good - 1 : first_good + 2], selected
    assert selected[-1] == "office"
    assert not s.selector.quarantined  # the honest service's wrong answer is not a lie
    office = s.selector.score("office")
    assert office.left_out == float(BAD_AT - 1) or office.frames >= s.selector.window  # trimmed, or aged out


def test_a_silent_service_ranks_below_one_answering_now() -> None:
    rng = np.random.default_rng(3)
    sim = SimFederation(np.random.default_rng(3), n_rooms=1)
    poses, _ = sim.walk([(0, 60)])
    vio = sim.vio(poses)
    good, other = Sim3(random_rotation(rng), rng.normal(size=3)), Sim3(random_rotation(rng), rng.normal(size=3))
    sel = Selector(window=10, horizon_s=20.0, fresh_s=3.0)
    # "early" answers very well for 8 s and then falls silent; "now" answers a little worse from t=5.
    for k in range(40):
        if k < 8:
            sel.add("early", float(k), vio[k], _noisy(rng, good.apply_pose(vio[k]), 0.005, 0.1), 0.95)
        if k >= 5:
            sel.add("now", float(k), vio[k], _noisy(rng, other.apply_pose(vio[k]), 0.05, 1.0), 0.9)
        if k == 9:  # both scored; early is better, and it answered 2 s ago: still fresh
            assert sel.best().service_id == "early"
        if k == 12:  # silent for 5 s: stale, ranks below the service answering now
            early = sel.score("early")
            assert early.status == "ok" and not early.fresh and early.ate_m < sel.score("now").ate_m
            assert [x.service_id for x in sel.ranking()] == ["now", "early"]
            assert sel.best().service_id == "now"
    # Past the horizon the silent service's answers have left the window: it is unscored.
    early = sel.score("early")
    assert early.status == "not_yet" and early.frames == 0 and "within the last 20 s" in early.reason
    assert sel.best(usable={"early"}) is None
    # The clock also moves without answers.
    sel.advance(39.0 + 25.0)
    assert sel.score("now").frames == 0


def test_one_wrong_answer_is_left_out_but_a_liar_is_still_caught() -> None:
    rng = np.random.default_rng(8)
    sim = SimFederation(np.random.default_rng(8), n_rooms=1)
    poses, _ = sim.walk([(0, 12)])
    vio = sim.vio(poses)
    X = Sim3(random_rotation(rng), rng.normal(size=3))
    honest = Selector(window=10)
    liar = Selector(window=10, quarantine=QuarantineRule(strikes=2))
    plain = Selector(window=10, trim=False)
    for k in range(10):
        C = _noisy(rng, X.apply_pose(vio[k]))
        bad = C.copy()
        bad[:3, 3] += rng.normal(size=3) / 0.3
        one_off = bad if k == 4 else C
        honest.add("h", float(k), vio[k], one_off, 0.3 if k == 4 else 0.9)
        plain.add("h", float(k), vio[k], one_off, 0.3 if k == 4 else 0.9)
        # Wrong in every other answer, with high claimed confidence.
        liar.add("l", float(k), vio[k], bad if k % 2 else C, 0.95)
        liar.score("l")  # one scoring pass per cycle, as the session does: strikes count per pass
    h, p = honest.score("h"), plain.score("h")
    assert h.status == "ok" and h.left_out == 4.0 and h.ate_m < 0.05 < p.ate_m
    assert liar.is_quarantined("l")


def _session_with(services: dict[str, DiscoveredService], handler, policy: Policy, **kw) -> Session:
    return Session(
        _Discoverer(services), httpx.AsyncClient(transport=httpx.MockTransport(handler)), None,  # type: ignore[arg-type]
        policy=policy, period_s=0.0, **kw,
    )  # fmt: skip


def _service(sid: str, m) -> DiscoveredService:
    inst = dnssd.ServiceInstance(sid, m.endpoint.host, 443, f"https://reg.example/{sid}", "0" * 64, 1)
    return DiscoveredService(sid, APEX, inst, m, "0" * 64, "dns")


def test_the_nearest_subset_goes_by_distance_to_each_coverage() -> None:
    # Four rooms 0, 20, 40 and 60 m east of the fix; listed out of order and named against it.
    names = ["d-room", "b-room", "a-room", "c-room"]
    services = {
        sid: _service(sid, service_manifest(sid, f"{sid}.example.test", room_polygon(LON + 0.00024 * k, LAT - 0.00004)))
        for k, sid in zip((2, 0, 3, 1), names, strict=True)
    }
    sent: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append(request.url.host.split(".")[1])
        return httpx.Response(200, json={"status": "failed", "message": "no"})

    async def go():
        s = _session_with(services, handler, Policy(max_services_per_cycle=2, subset="nearest"))
        s.next_frame = lambda: _frame(0)
        await s.step()
        return s

    s = asyncio.run(go())
    assert sorted(sent) == ["b-room", "c-room"], sent  # the two nearest, not the first two by name
    assert s._distance["b-room"] == 0.0 < s._distance["c-room"] < s._distance["d-room"] < s._distance["a-room"]


async def _frame(k: int) -> Frame:
    vio = np.eye(4)
    vio[0, 3] = 0.7 * k
    return Frame(f"frame-{k}".encode(), INTR, vio, float(k), gps=GpsFix(lat=LAT, lon=LON, accuracy_m=10))


def test_an_answer_whose_geopose_contradicts_the_signed_anchor_is_dropped() -> None:
    from openflame.protocol.pose import GeoPose, map_pose_to_geopose

    anchor = GeoPose.model_validate({"position": {"lat": LAT, "lon": LON, "h": 280.0},
                                     "quaternion": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})  # fmt: skip
    m = service_manifest("geo", "geo.example.test", room_polygon(LON - 0.00005, LAT - 0.00004))
    m = m.model_copy(update={"map": m.map.model_copy(update={"geo_anchor": anchor})})
    services = {"geo": _service("geo", m)}
    shift = {"m": 0.0}

    def handler(request: httpx.Request) -> httpx.Response:
        pose = RigidPose(np.eye(3), np.array([1.0, 2.0, 0.0]))
        gp = map_pose_to_geopose(pose, anchor)
        gp = gp.model_copy(update={"position": gp.position.model_copy(update={"h": gp.position.h + shift["m"]})})
        resp = LocalizationResponse(status="ok", service_id="geo", pose=pose.to_wire("geo-map"), geopose=gp,
                                    confidence={"value": 0.9, "method": "sim"})  # fmt: skip
        return httpx.Response(200, content=resp.model_dump_json(exclude_none=True).encode())

    async def go() -> list:
        s = _session_with(services, handler, Policy())
        out = []
        for k, dh in enumerate((0.0, 3.0)):
            shift["m"] = dh
            s.next_frame = lambda k=k: _frame(k)
            out.append((await s.step()).replies[0])
        return out

    honest, lying = asyncio.run(go())
    assert honest.ok and honest.error is None
    assert not lying.ok and "geopose disagrees" in lying.error and "3.00 m" in lying.error
