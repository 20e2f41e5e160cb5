"""Steps of the registry lifecycle, as an operator, an organization and a node perform them,
through an HTTP client of the registry API (FastAPI's ``TestClient`` or an ``httpx.Client``)."""

from __future__ import annotations

from typing import Any

import httpx

from openflame.protocol.keys import SigningKey
from openflame.protocol.registration import ServiceSpec, sign_node_request
from openflame.registry.store import RegistryStore

from .samples import star_polygon


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def admin(store: RegistryStore) -> dict[str, str]:
    token, _ = store.create_token(None, {"admin"}, "test operator")
    return bearer(token)


def make_org(client: httpx.Client, admin_h: dict[str, str], slug: str, name: str | None = None) -> dict[str, str]:
    """Create organization ``slug`` (named ``name``, else the slug in title case); its read and
    write token's header."""
    r = client.post("/v1/admin/organizations", json={"slug": slug, "name": name or slug.title()}, headers=admin_h)
    assert r.status_code == 201, r.text
    r = client.post(f"/v1/admin/organizations/{slug}/tokens", json={"scopes": ["read", "write"]}, headers=admin_h)
    assert r.status_code == 201, r.text
    return bearer(r.json()["token"])


def prove_domain_dns(client: httpx.Client, h: dict[str, str], dns_server, domain: str) -> None:
    r = client.post("/v1/org/domains", json={"name": domain, "method": "dns-01"}, headers=h)
    assert r.status_code == 201, r.text
    ch = r.json()["challenge"]
    dns_server.records[ch["name"]] = [ch["value"]]
    r = client.post(f"/v1/org/domains/{domain}/verify", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "verified", r.text


def enroll(client: httpx.Client, h: dict[str, str], label: str = "node") -> SigningKey:
    """A new node key, enrolled with the organization of token header ``h``."""
    key = SigningKey.generate()
    r = client.post("/v1/org/node-keys", json={"public_hex": key.public_key.public_hex, "label": label}, headers=h)
    assert r.status_code == 201, r.text
    return key


def spec(
    service_id: str, domain: str, lat: float = 40.4433, lon: float = -79.9436, size_m: float = 8.0, **extra: Any
) -> dict[str, Any]:
    poly = star_polygon(lat, lon, [size_m] * 4, 45)
    body = {
        "service_id": service_id,
        "name": f"room {service_id}",
        "endpoint_url": f"https://vps.{domain}/",
        "coverage": {
            "geometry": {"type": "Polygon", "coordinates": [[list(p) for p in poly.exterior.coords]]},
            "floors": ["1"],
        },
        "map": {"frame_id": f"{service_id}-map", "metric_scale": True},
        "capabilities": {"apis": ["openflame-localize/1"]},
    }
    body.update(extra)
    return body


def node_request(
    client: httpx.Client,
    key: SigningKey,
    apex: str,
    action: str,
    service_id: str,
    body: dict[str, Any] | None = None,
    document: bytes | None = None,
):
    doc = document or sign_node_request(
        key, action, apex, service_id, ServiceSpec.model_validate(body) if body else None
    )
    return client.post("/v1/nodes/requests", content=doc, headers={"Content-Type": "application/json"}), doc
