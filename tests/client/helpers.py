"""What the discovery, session, selection and hostile-answer tests share: the test registry's apex
and key, a fix near the demo building, and manifests of room-sized services."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path

from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig
from openflame.protocol.keys import KeySet, SigningKey
from openflame.protocol.manifest import ServiceManifest
from openflame.protocol.timefmt import format_time

APEX = "vps.test.openflame.example"
LAT, LON = 40.44334, -79.94372
REG = SigningKey.from_seed(b"r" * 32)
OTHER = SigningKey.from_seed(b"o" * 32)


def room_polygon(lon0: float, lat0: float = 40.44330) -> dict:
    """A room-sized rectangle (about 12 m x 10 m) with its south-west corner at (lon0, lat0)."""
    d, e = 0.00014, 0.00009
    return {
        "type": "Polygon",
        "coordinates": [[[lon0, lat0], [lon0 + d, lat0], [lon0 + d, lat0 + e], [lon0, lat0 + e], [lon0, lat0]]],
    }


def service_manifest(sid: str, domain: str, geom: dict, version: int = 1, expires_in: timedelta = timedelta(days=1)):
    """An unsigned public manifest of ``sid`` under APEX, issued two days ago."""
    now = datetime.now(UTC)
    return ServiceManifest(
        service_id=sid,
        version=version,
        issued=format_time(now - timedelta(days=2)),
        expires=format_time(now + expires_in),
        registry=APEX,
        organization={"domain": domain, "name": sid},
        endpoint={"url": f"https://vps.{domain}/"},
        node_key={"keyval": {"public": SigningKey.from_seed(sid.encode().ljust(32, b"x")).public_key.public_hex}},
        coverage={"geometry": geom},
        map={"frame_id": f"{sid}-map", "metric_scale": True},
        capabilities={"apis": ["openflame-localize/1"]},
        access={"mode": "public"},
    )


def pinned_config(state_dir: Path, dns_port: int, discovery_url: str) -> ClientConfig:
    """A client that trusts REG for APEX, asks the DNS server on loopback ``dns_port`` (0.5 s
    timeout) and falls back to ``discovery_url`` (a registry's ``/v1/discover``)."""
    ks = KeySet()
    ks.add(REG.public_key)
    pin = RegistryPin(APEX, ks, discovery_url=discovery_url)
    return ClientConfig((pin,), ResolverConfig(("127.0.0.1",), dns_port, 0.5), state_dir)
