"""Client discovery against the real registry and CoreDNS: exactly the services the protocol
says, with policy filters applied."""

from __future__ import annotations

import asyncio

import httpx
import numpy as np

from openflame.client.discovery import Discoverer
from openflame.client.policy import Policy
from openflame.demo.federation import geo_of


def test_discovery_finds_exactly_the_covering_services(federation, building, demo_maps, tmp_path):
    fed = federation
    sids = [fed.add_room(room, demo_maps[room.name]) for room in building.rooms]
    for sid, room in zip(sids, building.rooms, strict=True):
        fed.wait_published(sid, room)
    lab = building.rooms[0]

    async def go(lat: float, lon: float, r: float, policy: Policy | None = None, state: str = "c"):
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
    res = asyncio.run(go(lat, lon, 30.0, Policy(denied_domains={"city-museum.test"}), state="p"))
    assert sorted(s.service_id for s in res.services) == sorted([sids[0], sids[2]])
    dropped = {d.name: d.reason for d in res.dropped}
    assert dropped[sids[1]].startswith("policy")
    res = asyncio.run(go(lat, lon, 30.0, Policy(allowed_tlds={"edu"}), state="q"))
    assert res.services == [] and len(res.dropped) >= 3
