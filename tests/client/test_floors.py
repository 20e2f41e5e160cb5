"""Two services on one footprint and two floors (openflame.testbed.floors: real UDP DNS, signed
manifests and two localization nodes over loopback HTTP): discovery keeps and ranks the right
services for a fix on each floor and a fix without altitude; with the altitude known no image
reaches the other floor's node; a scripted climb re-selects within three cycles."""

from __future__ import annotations

import asyncio
import math

import httpx
import numpy as np
import pytest

from openflame.client.discovery import Discoverer
from openflame.client.fanout import Frame
from openflame.client.policy import Policy
from openflame.client.session import Session
from openflame.protocol import levels
from openflame.protocol.localization import GpsFix, Intrinsics
from openflame.testbed.floors import EYE_M, GROUND_ALT_M, STOREY_M, TwoFloors, camera, geo_of

GROUND = levels.Vertical(GROUND_ALT_M + EYE_M, 0.5)
UPSTAIRS = levels.Vertical(GROUND_ALT_M + STOREY_M + EYE_M, 0.5)
CENTRE = np.array([15.0, 10.0, 0.0])


@pytest.fixture(params=[True, False], ids=["hint", "no-hint"])
def floors(request):
    f = TwoFloors(hint=request.param)
    yield f
    f.close()


def _discover(f: TwoFloors, tmp_path, vertical, level=None):
    lat, lon = geo_of(CENTRE)

    async def go():
        async with Discoverer(f.config(tmp_path)) as d:
            return await d.discover(lat, lon, 5.0, Policy(https_only=False), vertical=vertical)

    return asyncio.run(go())


@pytest.mark.parametrize(
    ("vertical", "kept", "verdicts"),
    [
        (GROUND, ["ground"], ["meets"]),
        (UPSTAIRS, ["upstairs"], ["meets"]),
        (None, ["ground", "upstairs"], ["unknown", "unknown"]),
        (levels.Vertical(GROUND_ALT_M + EYE_M, None), ["ground", "upstairs"], ["unknown", "unknown"]),
        (levels.Vertical(GROUND_ALT_M + STOREY_M, 1.0), ["ground", "upstairs"], ["meets", "meets"]),
        (levels.Vertical(level=levels.NamedLevel("gates", 1)), ["upstairs"], ["meets"]),
        (levels.Vertical(GROUND_ALT_M + EYE_M, 0.5, level=levels.NamedLevel("gates", 1)), ["upstairs"], ["meets"]),
    ],
    ids=["ground", "upstairs", "no-altitude", "no-accuracy", "on-the-slab", "named-level", "named-beats-altitude"],
)
def test_discovery_keeps_and_ranks_by_floor(floors, tmp_path, vertical, kept, verdicts):
    res = _discover(floors, tmp_path, vertical)
    assert sorted(s.service_id for s in res.services) == kept
    assert {s.service_id: s.level.verdict for s in res.services} == dict(zip(kept, verdicts, strict=True))
    ranks = [s.level.rank for s in res.services]
    assert ranks == sorted(ranks)  # same floor first
    others = sorted(set(floors.services) - set(kept))
    assert sorted(d.name for d in res.dropped if d.reason == "other_level") == others
    hinted = "alt=" in next(r[3] for r in floors.records if r[2] == "TXT")
    # With the TXT hint the other floor's manifest is never fetched; without it, it is fetched and
    # dropped by its signed levels.
    assert res.manifests_fetched == (len(kept) if hinted else 2)
    assert sum(floors.manifest_gets.values()) == res.manifests_fetched


def test_same_floor_first_beside_a_service_without_levels(tmp_path):
    """A service without levels (unknown: it may be on any floor) ranks after the one whose level
    meets the fix, whatever order the DNS answers come in; the other floor's is left out."""
    f = TwoFloors(services={"ground": 0, "upstairs": 1, "lobby": None})
    try:
        for _ in range(3):
            res = _discover(f, tmp_path, GROUND)
            assert [s.service_id for s in res.services] == ["ground", "lobby"]
            assert [s.level.verdict for s in res.services] == ["meets", "unknown"]
    finally:
        f.close()


# ------------------------------------------------------------------ sessions against the two nodes

INTR = Intrinsics(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])


def _vio_from_world(T: np.ndarray) -> np.ndarray:
    """The device's VIO frame: gravity-aligned (z up), turned and shifted from the world, no drift."""
    c, s = math.cos(-0.4), math.sin(-0.4)
    V = np.eye(4)
    V[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    V[:3, 3] = [-2.0, 5.0, 0.0]
    return V @ T


def _session(f: TwoFloors, tmp_path, path: list[np.ndarray], fix_alt: float | None, level=None, **kw):
    k = {"i": -1}

    async def next_frame() -> Frame:
        k["i"] += 1
        i = k["i"]
        T = path[i]
        f.truth[i] = T
        lat, lon = geo_of(T[:3, 3])
        fix = GpsFix(lat=lat, lon=lon, accuracy_m=5.0, altitude_m=fix_alt, vertical_accuracy_m=0.5 if fix_alt else None)
        return Frame(f"frame-{i}".encode(), INTR, _vio_from_world(T), float(i), gps=fix)

    async def go():
        async with httpx.AsyncClient() as http, Discoverer(f.config(tmp_path), http=http) as d:
            s = Session(
                d, http, next_frame, policy=Policy(https_only=False, max_services_per_cycle=2), period_s=0.0,
                timeout_s=10.0, endpoint_for=f.endpoint_for, **kw,
            )  # fmt: skip
            events: list = []
            s.on("*", events.append)
            if level is not None:
                s.name_level(*level)
            reports = [await s.step() for _ in range(len(path))]
            return s, reports, events

    return asyncio.run(go())


def _walk(n: int, z: float, x0: float = 8.0) -> list[np.ndarray]:
    return [camera(np.array([x0 + 0.8 * i, 10.0 + 0.3 * (i % 3), z]), 0.1 * i) for i in range(n)]


def test_with_altitude_known_no_image_reaches_the_other_floor(tmp_path):
    f = TwoFloors()
    try:
        s, reports, _ = _session(f, tmp_path, _walk(8, EYE_M), GROUND_ALT_M + EYE_M)
        assert f.images["upstairs"] == 0
        assert f.images["ground"] >= 8
        assert s.selected == "ground" and reports[-1].status == "ok"
        assert reports[-1].level == levels.LevelRef("gates", 0, "Ground")
    finally:
        f.close()


def test_without_altitude_both_floors_get_images(tmp_path):
    """The same walk with a fix without altitude: both nodes are asked (what the altitude saves)."""
    f = TwoFloors()
    try:
        s, _reports, _ = _session(f, tmp_path, _walk(8, EYE_M), None)
        assert f.images["upstairs"] >= 1 and s.selected == "ground"
    finally:
        f.close()


@pytest.mark.parametrize(
    ("vio_up", "named"),
    [(None, False), ((0.0, 0.0, 1.0), False), ((0.0, 0.0, 1.0), True)],
    ids=["up-from-the-map", "vio-up-given", "named-level-no-altitude"],
)
def test_a_scripted_climb_reselects_within_three_cycles(tmp_path, vio_up, named):
    """Six frames on the ground floor, the stairs (z rises 3.5 m over four frames), six upstairs;
    the fix's altitude stays what it was downstairs (a GPS altitude that does not follow), or
    there is none and the app named the ground floor."""
    ground = _walk(6, EYE_M)
    stairs = [camera(np.array([13.0 + 0.8 * i, 11.0, EYE_M + STOREY_M * (i + 1) / 4]), 0.2) for i in range(4)]
    upstairs = _walk(6, EYE_M + STOREY_M, x0=17.0)
    f = TwoFloors()
    try:
        alt, level = (None, ("gates", 0)) if named else (GROUND_ALT_M + EYE_M, None)
        s, reports, events = _session(f, tmp_path, ground + stairs + upstairs, alt, level, vio_up=vio_up)
        assert [r.selected for r in reports[:6]][-1] == "ground"
        up_at = next(i for i, r in enumerate(reports) if r.selected == "upstairs")
        top = 6 + len(stairs) - 1  # the frame at the top of the stairs
        assert up_at <= top + 2, [r.selected for r in reports]  # within three cycles of reaching it
        assert any(e.kind == "floor_change" for e in events)
        # Once the climb excluded the ground floor, no frame went to its node.
        poses = 0
        for e in events:
            poses += e.kind == "pose"
            if e.kind == "discovered" and "ground" not in [x.service_id for x in e.data["result"].services]:
                break
        gone = poses  # the report of the cycle whose discovery left the ground floor out
        assert gone <= top + 1
        assert all("ground" not in r.sent_to for r in reports[gone:]), [r.sent_to for r in reports]
        assert reports[-1].level == levels.LevelRef("gates", 1, "1")
        if named:
            assert s.level == levels.NamedLevel("gates", 1)  # the named level followed the climb
    finally:
        f.close()


# ------------------------------------------------------------------ the shared vectors (client_floors.json)


@pytest.mark.parametrize("hint", [True, False], ids=["hint", "no-hint"])
def test_the_shared_two_floor_vectors(tmp_path, hint):
    """What the TypeScript client checks too (client-sdk/ts/test/floors.test.ts): the vector's
    signed manifests behind a real UDP DNS server and HTTP server, discovered at each fix."""
    from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig
    from openflame.protocol import dnssd
    from openflame.protocol.keys import KeySet
    from openflame.protocol.signing import MemoryVersionStore
    from openflame.protocol.timefmt import parse_time
    from openflame.testbed.peers import DnsServer, HttpServer
    from tests.conftest import load_vectors

    V = load_vectors("client_floors.json")
    docs = {s["service_id"]: s["document"].encode() for s in V["services"]}
    gets: list[str] = []

    def manifest(handler, body):
        sid = handler.path.rsplit("/", 1)[-1]
        gets.append(sid)
        return 200, "application/json", docs[sid]

    http = HttpServer({("GET", "/v1/manifests/"): manifest})
    records = []
    for s in V["services"]:
        h = (
            dnssd.LevelHint.from_txt({k: v for k, _, v in (x.partition("=") for x in s["hint_strings"])})
            if hint
            else None
        )
        url = f"{http.url}/v1/manifests/{s['service_id']}"
        inst = dnssd.ServiceInstance(s["service_id"], s["host"], s["port"], url, s["manifest_sha256"], 1, h)
        records += dnssd.records_for_service(inst, V["cells"], V["apex"])
    dns_server = DnsServer(V["apex"], records)
    keys = KeySet.from_dict(load_vectors("manifest_signatures.json")["keyset"])
    now = parse_time(V["now"])
    try:
        for c in V["cases"]:
            gets.clear()
            cfg = ClientConfig((RegistryPin(V["apex"], keys, url=http.url),),
                               ResolverConfig(("127.0.0.1",), dns_server.port, 0.5), tmp_path)  # fmt: skip
            lv = c.get("level")
            vt = levels.Vertical(c.get("altitude_m"), c.get("vertical_accuracy_m"),
                                 level=levels.NamedLevel(lv["building"], lv["ordinal"]) if lv else None)  # fmt: skip

            async def go(cfg=cfg, vt=vt, c=c):
                async with Discoverer(cfg, version_stores={V["apex"]: MemoryVersionStore()}) as d:
                    d.verifier(cfg.registries[0]).clock = lambda: now
                    return await d.discover(c["lat"], c["lon"], c["accuracy_m"], Policy(https_only=False), vertical=vt)

            res = asyncio.run(go())
            assert sorted(s.service_id for s in res.services) == c["kept"], c["fix"]
            assert len(gets) == (c["fetched_with_hint"] if hint else c["fetched_without_hint"]), c["fix"]
    finally:
        dns_server.close()
        http.close()


def test_the_altitude_never_leaves_the_device():
    """share_gps sends the horizontal fix only: a node needs no more, and one before 1.3 refuses
    unknown fields."""
    from openflame.client.fanout import build_request

    fix = GpsFix(lat=40.4, lon=-79.9, accuracy_m=5.0, altitude_m=281.5, vertical_accuracy_m=0.5)
    frame = Frame(b"x", INTR, np.eye(4), 1.0, gps=fix)
    wire = build_request(frame, "r", share_gps=True).model_dump(mode="json", exclude_none=True)
    assert wire["gps"] == {"lat": 40.4, "lon": -79.9, "accuracy_m": 5.0}
    assert "gps" not in build_request(frame, "r").model_dump(mode="json", exclude_none=True)


def test_a_named_level_keeps_the_session_on_it(tmp_path):
    """No altitude, but the app names the upstairs level: only the upstairs node gets frames;
    naming none again brings both floors back."""
    f = TwoFloors()
    try:
        path = _walk(6, EYE_M + STOREY_M)
        k = {"i": -1}

        async def next_frame() -> Frame:
            k["i"] += 1
            T = path[k["i"] % len(path)]
            f.truth[k["i"]] = T
            lat, lon = geo_of(T[:3, 3])
            return Frame(f"frame-{k['i']}".encode(), INTR, _vio_from_world(T), float(k["i"]),
                         gps=GpsFix(lat=lat, lon=lon, accuracy_m=5.0))  # fmt: skip

        async def go():
            async with httpx.AsyncClient() as http, Discoverer(f.config(tmp_path), http=http) as d:
                s = Session(d, http, next_frame, policy=Policy(https_only=False, max_services_per_cycle=2),
                            period_s=0.0, timeout_s=10.0, endpoint_for=f.endpoint_for)  # fmt: skip
                s.name_level("gates", 1)
                first = [await s.step() for _ in range(4)]
                s.name_level(None)
                second = await s.step()
                return s, first, second

        s, first, second = asyncio.run(go())
        assert f.images["ground"] == 0 and f.images["upstairs"] >= 4
        assert all(r.sent_to == ["upstairs"] for r in first)
        assert second.rediscovered and sorted(s.services) == ["ground", "upstairs"]
    finally:
        f.close()
