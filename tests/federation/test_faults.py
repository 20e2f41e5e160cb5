"""Fault and abuse tests of a running federation: every component is a real process."""

from __future__ import annotations

import asyncio
import os
import signal
import sys
import time
from pathlib import Path

import httpx
import pytest

from openflame.client.discovery import Discoverer
from openflame.client.policy import Policy
from openflame.client.selector import QuarantineRule, Selector
from openflame.client.session import Session
from openflame.testbed.demo import Walker
from tests.protocol.helpers import star_polygon

HERE = Path(__file__).parent


#: The testbed's nodes speak plain http (on loopback, under names its DNS resolves).
HTTP_OK = Policy(https_only=False)


def lab_walker(building) -> Walker:
    w = Walker(building, 2026, 1.0)
    n = next(i for i in range(len(w.gt)) if w.where(i) != "lab")  # the frames inside the lab
    w.gt, w.vio = w.gt[:n], w.vio[:n]
    return w


def session(fed, disc, http, walker, **kw) -> Session:
    return fed.session(disc, http, walker.next_frame, **kw)


async def steps(s: Session, n: int) -> list:
    return [await s.step() for _ in range(n)]


def test_registry_killed_mid_session(federation, building, demo_maps, tmp_path):
    """DNS and cached manifests keep discovery going without the registry; the node keeps serving."""
    fed, lab = federation, building.rooms[0]
    sid = fed.add_room(lab, demo_maps["lab"])
    fed.wait_published(sid, lab)

    async def go() -> None:
        cfg = fed.client_config(tmp_path / "client")
        async with httpx.AsyncClient() as http, Discoverer(cfg, http=http) as disc:
            walker = lab_walker(building)
            s = session(fed, disc, http, walker)
            reps = await steps(s, 3)
            assert reps[-1].selected == sid
            fed.kill("registry")
            with pytest.raises(httpx.ConnectError):
                httpx.get(f"{fed.registry_url}/health", timeout=1)
            # A rediscovery now: DNS answers, the manifest comes from the client's cache (same digest).
            fix = (await walker.next_frame()).gps
            res = await disc.discover(fix.lat, fix.lon, fix.accuracy_m, HTTP_OK)
            assert [x.service_id for x in res.services] == [sid], res.to_json() if hasattr(res, "to_json") else res
            # The node still localizes.
            reps = await steps(s, 2)
            assert all(r.replies and r.replies[0].ok for r in reps)
            # A client that never saw the manifest cannot verify it without the registry: dropped, with a reason.
            async with Discoverer(fed.client_config(tmp_path / "fresh"), http=http) as fresh:
                res2 = await fresh.discover(fix.lat, fix.lon, fix.accuracy_m, HTTP_OK)
                assert res2.services == [] and any(d.name == sid for d in res2.dropped)

    asyncio.run(go())


def test_coredns_restarted(federation, building, demo_maps, tmp_path):
    """CoreDNS restarts on the same zone files: answers resume with nothing republished; meanwhile
    the client falls back to the registry's HTTP discovery."""
    fed, lab = federation, building.rooms[0]
    sid = fed.add_room(lab, demo_maps["lab"])
    fed.wait_published(sid, lab)
    zones_before = {p.name: p.read_bytes() for p in fed.zone_dir.glob("db.*")}

    async def discover(state: str) -> list[str]:
        async with httpx.AsyncClient() as http, Discoverer(fed.client_config(tmp_path / state), http=http) as disc:
            fix = (await lab_walker(building).next_frame()).gps
            res = await disc.discover(fix.lat, fix.lon, fix.accuracy_m, HTTP_OK)
            return [x.service_id for x in res.services]

    fed.stop_dns()
    assert asyncio.run(discover("during")) == [sid]  # HTTP discovery fallback
    fed.start_dns()
    assert fed.wait_published(sid, lab, timeout=5) < 5
    assert {p.name: p.read_bytes() for p in fed.zone_dir.glob("db.*")} == zones_before
    assert asyncio.run(discover("after")) == [sid]


def test_hanging_node_does_not_delay_the_client(federation, building, demo_maps, tmp_path):
    fed, lab = federation, building.rooms[0]
    sid = fed.add_room(lab, demo_maps["lab"])
    fed.wait_published(sid, lab)
    node = fed.procs[sid].proc
    os.kill(node.pid, signal.SIGSTOP)  # the process hangs: accepts nothing, answers nothing
    try:

        async def go() -> tuple[float, object]:
            # httpx's own timeout far away (120 s): only the session's 2 s deadline can end the wait.
            async with (
                httpx.AsyncClient(timeout=120.0) as http,
                Discoverer(fed.client_config(tmp_path / "c"), http=http) as d,
            ):
                s = session(fed, d, http, lab_walker(building), timeout_s=2.0)
                t0 = time.perf_counter()
                rep = await s.step()
                return time.perf_counter() - t0, rep

        elapsed, rep = asyncio.run(go())
        assert rep.sent_to == [sid] and not rep.replies[0].ok and rep.replies[0].error
        # The 2 s deadline plus discovery and rendering the frame, with room for a slow machine;
        # without the deadline the step would wait for httpx's 120 s.
        assert elapsed < 2.0 + 15.0
    finally:
        os.kill(node.pid, signal.SIGCONT)


def test_malicious_node_is_quarantined(federation, building, demo_maps, tmp_path):
    """Mallory registers the lab's space with a node that shifts honest answers by 2 m and claims 0.99."""
    fed, lab = federation, building.rooms[0]
    honest = fed.add_room(lab, demo_maps["lab"])
    upstream = f"http://127.0.0.1:{fed.nodes[honest]['port']}"
    liar = fed.add_room(
        lab,
        None,
        command=[sys.executable, str(HERE / "liar.py"), "--upstream", upstream, "--shift", "1.5"],
        org=("mallory", "Mallory", "mallory.test"),
    )
    fed.wait_published(liar, lab)

    async def go() -> Session:
        async with httpx.AsyncClient() as http, Discoverer(fed.client_config(tmp_path / "c"), http=http) as d:
            s = session(
                fed,
                d,
                http,
                lab_walker(building),
                policy=Policy(max_services_per_cycle=3, https_only=False),
                selector=Selector(quarantine=QuarantineRule()),
            )
            await steps(s, 5)
            return s

    s = asyncio.run(go())
    assert liar in s.selector.quarantined, s.selector.quarantined
    assert honest not in s.selector.quarantined
    assert s.selected == honest


def test_huge_coverage_refused_and_privacy_budget(federation, building, demo_maps, tmp_path):
    fed, lab = federation, building.rooms[0]
    honest = fed.add_room(lab, demo_maps["lab"])
    # Mallory tries to claim a 2 km-wide area around the lab to harvest images.
    h = fed.onboard("mallory", "Mallory", "mallory.test")
    spec = fed.nodes[honest]["spec"].model_dump(mode="json")
    lat, lon = (
        spec["coverage"]["geometry"]["coordinates"][0][0][1],
        spec["coverage"]["geometry"]["coordinates"][0][0][0],
    )
    poly = star_polygon(lat, lon, [1000.0] * 4, 45)
    spec.update(service_id="mallory-harvest", endpoint_url="http://vps.mallory.test:9/")
    spec["coverage"]["geometry"] = {"type": "Polygon", "coordinates": [[list(p) for p in poly.exterior.coords]]}
    r = fed.api.put("/v1/org/services/mallory-harvest", json=spec, headers=h)
    assert r.status_code == 422 and r.json()["error"] == "coverage_too_large"
    assert (
        fed.api.get("/v1/discover", params={"lat": lat, "lon": lon, "radius": 50}).json()["services"][0]["service_id"]
        == honest
    )
    # A second service in the same room (Mallory's copy of the map), and a client whose budget is
    # one service per frame: each frame goes to at most one of them.
    liar = fed.add_room(lab, demo_maps["lab"], org=("mallory", "Mallory", "mallory.test"), token=h)
    fed.wait_published(liar, lab)

    async def go() -> list:
        async with httpx.AsyncClient() as http, Discoverer(fed.client_config(tmp_path / "c"), http=http) as d:
            s = session(fed, d, http, lab_walker(building), policy=Policy(max_services_per_cycle=1, https_only=False))
            reps = await steps(s, 4)
            assert len(s.services) == 2
            return reps

    for rep in asyncio.run(go()):
        assert len(rep.sent_to) <= 1
