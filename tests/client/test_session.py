"""The session loop end to end over real loopback peers: DNS-SD, manifests, and nodes answering
from a simulated world (the frame's image bytes name the frame; the node looks its truth up)."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np

from openflame.client.discovery import Discoverer
from openflame.client.fanout import Frame
from openflame.client.policy import Policy
from openflame.client.session import Session
from openflame.protocol import coverage, covering, dnssd
from openflame.protocol.localization import GpsFix, Intrinsics, LocalizationResponse
from openflame.protocol.pose import RigidPose
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.testbed.peers import DnsServer, HttpServer, form_parts
from openflame.testbed.simulator import Federation as SimFederation

from .helpers import APEX, LAT, LON, REG, pinned_config, room_polygon, service_manifest


def test_session_selects_the_honest_service_quarantines_the_liar_and_emits_poses(tmp_path) -> None:
    _run_session(tmp_path, 11)


def _run_session(tmp_path, seed: int) -> None:
    sim = SimFederation(np.random.default_rng(seed), n_rooms=1)
    poses, rooms = sim.walk([(0, 12)])
    vio = sim.vio(poses)
    models = {"room-0": sim.services["room-0"], "malicious": sim.services["malicious"]}

    def node(sid):
        def route(handler, body):
            parts = form_parts(handler, body)
            k = int(parts["image"].decode().split("-")[1])
            req = json.loads(parts["request"])
            # One generator per (service, frame): the answers do not depend on the order in
            # which the server's threads happen to serve the two concurrent requests.
            rng = np.random.default_rng([seed, k, sorted(models).index(sid)])
            C, conf = models[sid].answer(rng, poses[k], rooms[k])
            resp = LocalizationResponse(
                status="ok", service_id=sid, request_id=req["request_id"], timestamp=req["timestamp"],
                pose=RigidPose(C[:3, :3], C[:3, 3]).to_wire(f"{sid}-map"),
                confidence={"value": conf, "method": "sim"},
            )  # fmt: skip
            return 200, "application/json", resp.model_dump_json(exclude_none=True).encode()

        return route

    docs: dict[str, bytes] = {}
    http = HttpServer(
        {
            ("GET", "/v1/manifests/"): lambda h, b: (200, "application/json", docs[h.path.rsplit("/", 1)[-1]]),
            ("POST", "/room-0/v1/localize"): node("room-0"),
            ("POST", "/malicious/v1/localize"): node("malicious"),
        }
    )
    records = []
    for sid, lon0 in (("room-0", -79.94380), ("malicious", -79.94366)):
        m = service_manifest(sid, f"{sid}.example.test", room_polygon(lon0))
        doc = sign_manifest(m, [REG])
        docs[sid] = doc
        inst = dnssd.ServiceInstance(
            sid, m.endpoint.host, 443, f"{http.url}/v1/manifests/{sid}", manifest_digest(doc), 1
        )
        records += dnssd.records_for_service(
            inst, covering.cover_polygon(coverage.parse_coverage(room_polygon(lon0))).cells, APEX
        )
    dns_server = DnsServer(APEX, records)
    cfg = pinned_config(tmp_path, dns_server.port, f"{http.url}/v1/discover")
    intr = Intrinsics(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    k = {"i": -1}

    async def next_frame() -> Frame:
        k["i"] += 1
        i = k["i"]
        return Frame(f"frame-{i}".encode(), intr, vio[i], float(i), gps=GpsFix(lat=LAT, lon=LON, accuracy_m=10))

    events: list[str] = []

    async def go():
        # A generous timeout: a slow CI machine must not turn answers into timeouts.
        async with httpx.AsyncClient() as client, Discoverer(cfg, http=client) as d:
            s = Session(
                d, client, next_frame, policy=Policy(max_services_per_cycle=2), period_s=0.0, timeout_s=10.0,
                endpoint_for=lambda svc: f"{http.url}/{svc.service_id}/",  # *.example.test does not resolve here
            )  # fmt: skip
            s.on("*", lambda e: events.append(e.kind))
            reports = [await s.step() for _ in range(8)]
            return s, reports

    try:
        s, reports = asyncio.run(go())
    finally:
        dns_server.close()
        http.close()
    assert reports[0].rediscovered and not reports[1].rediscovered
    assert sorted(s.services) == ["malicious", "room-0"]
    assert reports[0].status == "not_yet" and reports[0].app_pose is None
    assert s.selector.is_quarantined("malicious")
    assert s.selected == "room-0" and "selected" in events and "quarantined" in events
    last = reports[-1]
    assert last.status == "ok" and last.sent_to == ["room-0"]  # trust holds: one service per cycle
    # The map pose agrees with the truth in room-0's map to VPS/VIO accuracy.
    truth = sim.services["room-0"].world_from_map.inverse().apply_pose(poses[7])
    assert np.linalg.norm(last.map_pose[:3, 3] - truth[:3, 3]) < 0.3
