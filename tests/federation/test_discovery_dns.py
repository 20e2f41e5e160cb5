"""Client discovery against the real registry and CoreDNS: exactly the services the protocol
says, with policy filters applied."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np

from openflame.client.discovery import Discoverer
from openflame.client.policy import Policy
from openflame.testbed.federation import geo_of
from tests.federation.zonetamper import rewrite_zones


def test_discovery_finds_exactly_the_covering_services(federation, building, demo_maps, tmp_path):
    fed = federation
    sids = [fed.add_room(room, demo_maps[room.name]) for room in building.rooms]
    for sid, room in zip(sids, building.rooms, strict=True):
        fed.wait_published(sid, room)
    lab = building.rooms[0]

    async def go(lat: float, lon: float, r: float, policy: Policy | None = None, state: str = "c"):
        # The demo's nodes serve plain http under .test names: allowed explicitly (https_only is the default).
        policy = policy or Policy(https_only=False)
        async with httpx.AsyncClient() as http, Discoverer(fed.client_config(tmp_path / state), http=http) as d:
            return await d.discover(lat, lon, r, policy)

    # Inside the lab, a 2 m fix meets only the lab (rooms are 2 m apart at the walls).
    lat, lon = geo_of(np.array([*lab.centre, 0.0]))
    res = asyncio.run(go(lat, lon, 2.0))
    assert [s.service_id for s in res.services] == [sids[0]]
    assert {d.name for d in res.dropped} <= set(sids[1:])  # cells are shared; coverage decides
    # A 30 m fix from the corridor meets all three.
    lat, lon = geo_of(np.array([15.0, 1.25, 0.0]))
    res = asyncio.run(go(lat, lon, 30.0))
    assert sorted(s.service_id for s in res.services) == sorted(sids)
    for s in res.services:
        assert s.manifest.organization.domain.endswith(".test")
        assert s.manifest.map.geo_anchor is not None
    # Policy: a denied domain is dropped with a reason the app can read.
    res = asyncio.run(go(lat, lon, 30.0, Policy(denied_domains={"city-museum.test"}, https_only=False), state="p"))
    assert sorted(s.service_id for s in res.services) == sorted([sids[0], sids[2]])
    dropped = {d.name: d.reason for d in res.dropped}
    assert dropped[sids[1]].startswith("policy")
    res = asyncio.run(go(lat, lon, 30.0, Policy(allowed_tlds={"edu"}, https_only=False), state="q"))
    assert res.services == [] and len(res.dropped) >= 3


def test_dropped_with_reasons_through_real_dns(federation, building, demo_maps, tmp_path):
    """Wrong pinned keys, a rolled-back version, a digest that DNS does not vouch for: each service
    is dropped with a reason code the app can read."""
    from openflame.client.config import FileVersionStore
    from openflame.protocol.keys import KeySet, SigningKey

    fed, lab = federation, building.rooms[0]
    sid = fed.add_room(lab, demo_maps["lab"])
    fed.wait_published(sid, lab)
    lat, lon = geo_of(np.array([*lab.centre, 0.0]))

    async def go(cfg, **kw):
        async with httpx.AsyncClient() as http, Discoverer(cfg, http=http, **kw) as d:
            return await d.discover(lat, lon, 3.0)

    def reasons(res) -> dict[str, str]:
        return {d.name: d.reason for d in res.dropped}

    # Keys pinned for another registry key: the manifest's signature is not by a trusted key.
    cfg = fed.client_config(tmp_path / "k")
    other = KeySet()
    other.add(SigningKey.generate().public_key)
    cfg = type(cfg)(
        registries=(type(cfg.registries[0])(**{**cfg.registries[0].__dict__, "keys": other}),),
        resolver=cfg.resolver,
        state_dir=cfg.state_dir,
    )
    assert reasons(asyncio.run(go(cfg)))[sid] == "untrusted_key"
    # The client has seen version 99 before: version 1 is a rollback.
    cfg = fed.client_config(tmp_path / "r")
    store = FileVersionStore(tmp_path / "r" / "versions.json")
    store.put(sid, 99, "0" * 64)
    assert reasons(asyncio.run(go(cfg, version_stores={"vps.test": store})))[sid] == "rollback"
    # DNS vouches for other bytes than the registry serves (a tampered TXT digest in the zone).
    real = fed.api.get(f"/v1/manifests/{sid}").headers["etag"].strip('"')
    assert rewrite_zones(fed.zone_dir, lambda line: line.replace(real, "f" * 64) if " TXT " in line else line)
    deadline = time.time() + 10
    while True:
        res = asyncio.run(go(fed.client_config(tmp_path / f"d{deadline}")))
        if reasons(res).get(sid) == "digest_mismatch" or time.time() > deadline:
            break
    assert reasons(res)[sid] == "digest_mismatch"


def test_stopping_a_node_removes_it_from_dns(federation, building, demo_maps):
    """A node deregisters on a clean shutdown (SIGTERM): its PTR leaves DNS; its peers stay."""
    fed = federation
    lab, museum = building.rooms[0], building.rooms[1]
    a = fed.add_room(lab, demo_maps["lab"])
    b = fed.add_room(museum, demo_maps["museum"])
    fed.wait_published(a, lab)
    fed.wait_published(b, museum)
    fed.procs[a].stop()
    assert fed.wait_published(a, lab, present=False, timeout=15) < 15
    assert fed.wait_published(b, museum, timeout=1) < 1
