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


def _session(f: TwoFloors, tmp_path, path: list[np.ndarray], fix_alt: float | None, **kw):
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


@pytest.mark.parametrize("vio_up", [None, (0.0, 0.0, 1.0)], ids=["up-from-the-map", "vio-up-given"])
def test_a_scripted_climb_reselects_within_three_cycles(tmp_path, vio_up):
    """Six frames on the ground floor, the stairs (z rises 3.5 m over four frames), six upstairs;
    the fix's altitude stays what it was downstairs (a GPS altitude that does not follow)."""
    ground = _walk(6, EYE_M)
    stairs = [camera(np.array([13.0 + 0.8 * i, 11.0, EYE_M + STOREY_M * (i + 1) / 4]), 0.2) for i in range(4)]
    upstairs = _walk(6, EYE_M + STOREY_M, x0=17.0)
    f = TwoFloors()
    try:
        _s, reports, events = _session(f, tmp_path, ground + stairs + upstairs, GROUND_ALT_M + EYE_M, vio_up=vio_up)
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
    finally:
        f.close()
