"""Protocol versions 1 and 2 side by side (docs/protocol.md §6): a deployed client of version 1
keeps finding every service while the registry publishes version 2, and a client of version 2
reads both the new sharded names and a registry that still publishes only version 1."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Iterator
from pathlib import Path

import pytest
from shapely.geometry import box

from openflame.client.discovery import Discoverer
from openflame.protocol import dnssd
from openflame.testbed.peers import DnsServer

from . import v1
from .conftest import APEX
from .federation import CoreDnsPublication
from .v1 import discovery as v1_discovery

LAT, LON = 40.4433, -79.9436


def rooms(fed: CoreDnsPublication, n: int) -> list:
    """n rooms of 8 m x 8 m, 12 m apart in a row, so a 60 m fix meets them all."""
    d = 1 / 111_320
    out = []
    for i in range(n):
        lon0 = LON + 12 * i * d / math.cos(math.radians(LAT))
        poly = box(lon0, LAT, lon0 + 8 * d / math.cos(math.radians(LAT)), LAT + 8 * d)
        out.append(fed.service(f"room-{i}", poly))
    return out


@pytest.fixture(scope="module")
def fed(coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[CoreDnsPublication]:
    f = CoreDnsPublication(tmp_path_factory.mktemp("versions"), coredns_binary)
    f.publish(rooms(f, 5))
    yield f
    f.close()


def test_a_version_1_client_still_finds_every_service(fed: CoreDnsPublication, tmp_path: Path):
    """The frozen version-1 client (tests/dns/v1) follows the version-1 PTRs to the version-1
    instance names (txtvers=1) and verifies every manifest; the version-2 PTRs it does not
    understand are dropped one by one as bad records, never the services."""
    res, d = fed.discover(v1_discovery.Discoverer, tmp_path, LAT, LON + 0.0003, 60)
    assert sorted(s.service_id for s in res.services) == sorted(fed.services)
    assert {s.via for s in res.services} == {"dns"}
    assert res.methods == {APEX: "dns"}
    assert {dr.reason for dr in res.dropped} <= {"bad_records"}
    assert all(v1.dnssd.SERVICE_TYPE in dr.name and "not an instance" in dr.message for dr in res.dropped)
    queried = {name for name, rdtype in d.dns.cache._d if rdtype == "SRV"}
    assert queried == {dnssd.legacy_instance_name(sid, APEX) + "." for sid in fed.services}


def test_a_version_2_client_uses_the_sharded_names(fed: CoreDnsPublication, tmp_path: Path):
    res, d = fed.discover(Discoverer, tmp_path, LAT, LON + 0.0003, 60)
    assert sorted(s.service_id for s in res.services) == sorted(fed.services)
    assert res.dropped == []
    queried = {name for name, rdtype in d.dns.cache._d if rdtype == "SRV"}
    assert queried == {dnssd.instance_name(sid, APEX) + "." for sid in fed.services}


def test_a_version_2_client_reads_a_version_1_registry(fed: CoreDnsPublication, tmp_path: Path):
    """A registry not yet upgraded publishes only version-1 records (v1.dnssd): still found."""
    records = []
    for s in fed.services.values():
        i = s.instance
        old = v1.dnssd.ServiceInstance(
            i.service_id, i.host, i.port, i.manifest_url, i.manifest_sha256, i.manifest_version
        )
        records += v1.dnssd.records_for_service(old, list(s.cells), APEX)
    server = DnsServer(APEX, records)
    try:
        cfg = fed.config(tmp_path)
        cfg = type(cfg)(cfg.registries, type(cfg.resolver)(("127.0.0.1",), server.port, 2.0), tmp_path)

        async def go():
            async with Discoverer(cfg) as d:
                return await d.discover(LAT, LON + 0.0003, 60)

        res = asyncio.run(go())
    finally:
        server.close()
    assert sorted(s.service_id for s in res.services) == sorted(fed.services)
    assert res.dropped == []
