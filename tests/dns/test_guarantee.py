"""The discovery guarantee (docs/protocol.md §5) under the sharded layout, through real DNS.

tests/protocol/test_covering.py proves it on cell sets: a coverage with a point within r of the
fix meets the query cells. Here the same random cases go all the way: each polygon is registered
as a service with a signed manifest, published by the DNS part into CoreDNS (PTRs in two-character
shards, SRV/TXT under the service's hashed shard, the version-1 names too), and the client of this
version, querying only DNS, must find it at the fix; and every cell of every covering must answer
with the service's instance name, whose SRV and TXT answer too.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, assume, given, settings
from hypothesis import strategies as st

from openflame.client.discovery import Discoverer
from openflame.protocol import covering, dnssd
from tests.protocol.helpers import destination, star_polygon

from .conftest import APEX
from .federation import CoreDnsPublication

# A fix, a radius within the guarantee, and a polygon with a point at most r from the fix.
case = st.fixed_dictionaries(
    {
        "lat": st.floats(-covering.GUARANTEED_MAX_ABS_LAT, covering.GUARANTEED_MAX_ABS_LAT),
        "lon": st.floats(-179.9, 179.9),
        "r": st.floats(0.0, covering.GUARANTEED_RADIUS_M),
        "frac": st.floats(0.0, 1.0),
        "bearing": st.floats(0, 360),
        "size": st.lists(st.floats(0.5, 400.0), min_size=3, max_size=8),
        "rot": st.floats(0, 360),
    }
)


@pytest.fixture(scope="module")
def fed(coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[CoreDnsPublication]:
    f = CoreDnsPublication(tmp_path_factory.mktemp("guarantee"), coredns_binary)
    yield f
    f.close()


# Each example publishes up to a dozen services into CoreDNS and discovers each: no shrinking
# (it takes minutes); a failure prints the whole example.
@settings(
    max_examples=6,
    deadline=None,
    phases=[Phase.explicit, Phase.reuse, Phase.generate],
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(cases=st.lists(case, min_size=6, max_size=12))
def test_every_covering_service_is_found_at_every_fix_within_the_bound(fed: CoreDnsPublication, tmp_path: Path, cases):
    services, fixes = [], []
    for i, c in enumerate(cases):
        x_lat, x_lon = destination(c["lat"], c["lon"], c["bearing"], c["frac"] * c["r"])
        poly = star_polygon(x_lat, x_lon, c["size"], c["rot"])
        minx, _, maxx, _ = poly.bounds
        assume(maxx - minx < 180 and poly.is_valid and poly.area > 0)
        services.append(fed.service(f"g{i}", poly))
        fixes.append((c["lat"], c["lon"], c["r"]))
    fed.publish(services)
    for svc in services:
        sid = svc.instance.service_id
        target = dnssd.instance_name(sid, APEX) + "."
        # Every cell of the covering answers with the version-2 name (and the version-1 one) ...
        for cell in svc.cells:
            r = fed.query(dnssd.browse_name(cell, APEX), "PTR")
            assert target in {rd.to_text() for rrs in r.answer for rd in rrs}, (sid, cell)
        # ... whose SRV and TXT answer.
        assert (
            dnssd.parse_instance(
                sid, fed.query(target, "SRV").answer[0][0], list(fed.query(target, "TXT").answer[0][0].strings)
            )
            == svc.instance
        )
    for svc, (lat, lon, r) in zip(services, fixes, strict=True):
        res, _ = fed.discover(Discoverer, tmp_path / f"state-{fed.generation}", lat, lon, r)  # a new device
        assert res.methods == {APEX: "dns"}
        found = {s.service_id for s in res.services}
        assert svc.instance.service_id in found, (svc.instance.service_id, lat, lon, r, res.dropped)
