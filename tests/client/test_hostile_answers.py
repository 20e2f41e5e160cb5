"""Hostile DNS answers and registry answers against the client (docs/security.md, finding 4
and the smaller ones): a TXT url that points elsewhere, a plain-http endpoint, an endless discovery answer.
Real DNS and HTTP servers on loopback; the attacker's server counts what reaches it."""

from __future__ import annotations

import asyncio
from datetime import timedelta

from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig
from openflame.client.discovery import MAX_DISCOVERY_BYTES, Discoverer
from openflame.client.policy import Policy
from openflame.protocol import coverage, covering, dnssd
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.testbed.peers import DnsServer, HttpServer

from .helpers import APEX, LAT, LON, REG, room_polygon, service_manifest


def _world(records_for, registry: HttpServer) -> tuple[DnsServer, ClientConfig]:
    records = []
    for sid, url, digest, host in records_for:
        inst = dnssd.ServiceInstance(sid, host, 443, url, digest, 1)
        cells = covering.cover_polygon(coverage.parse_coverage(room_polygon(-79.94380))).cells
        records += dnssd.records_for_service(inst, cells, APEX)
    dns_server = DnsServer(APEX, records)
    ks = KeySet()
    ks.add(REG.public_key)
    pin = RegistryPin(APEX, ks, url=registry.url, discovery_url=f"{registry.url}/v1/discover")
    return dns_server, ClientConfig((pin,), ResolverConfig(("127.0.0.1",), dns_server.port, 0.5), None)  # type: ignore[arg-type]


def _discover(cfg: ClientConfig, tmp_path, radius: float = 10.0, policy: Policy | None = None):
    cfg = ClientConfig(cfg.registries, cfg.resolver, tmp_path)

    async def go():
        async with Discoverer(cfg) as d:
            return await d.discover(LAT, LON, radius, policy)

    return asyncio.run(go())


def test_a_txt_url_outside_the_pinned_registry_is_never_fetched(tmp_path) -> None:
    """A forged DNS answer points the manifest URL at the attacker's server (which would learn the
    device's address and rough location); the client drops the service without a request."""
    m = service_manifest("lab-a", "robotics.example.edu", room_polygon(-79.94380), expires_in=timedelta(days=1))
    doc = sign_manifest(m, [REG])
    attacker = HttpServer({("GET", "/"): lambda h, b: (200, "application/json", doc)})
    registry = HttpServer({("GET", "/v1/manifests/"): lambda h, b: (200, "application/json", doc)})
    dns_server, cfg = _world(
        [("lab-a", f"{attacker.url}/v1/manifests/lab-a", manifest_digest(doc), "vps.robotics.example.edu")], registry
    )
    try:
        res = _discover(cfg, tmp_path)
    finally:
        dns_server.close()
        attacker.close()
        registry.close()
    assert res.services == []
    (dropped,) = res.dropped
    assert dropped.name == "lab-a" and dropped.reason == "bad_records" and "pinned registry" in dropped.message
    assert attacker.hits == []


def test_plain_http_endpoints_are_dropped_unless_on_loopback(tmp_path) -> None:
    docs = {}
    for sid, domain, url in (
        ("plain", "robotics.example.edu", "http://vps.robotics.example.edu/"),
        ("local", "lab.localhost", "http://vps.lab.localhost:8080/"),  # RFC 6761: always loopback
    ):
        m = service_manifest(sid, domain, room_polygon(-79.94380), expires_in=timedelta(days=1))
        m = m.model_copy(update={"endpoint": m.endpoint.model_copy(update={"url": url})})
        docs[sid] = sign_manifest(m, [REG])
    def manifest(h, b):
        return 200, "application/json", docs[h.path.rsplit("/", 1)[-1]]

    registry = HttpServer({("GET", "/v1/manifests/"): manifest})
    rows = [(sid, f"{registry.url}/v1/manifests/{sid}", manifest_digest(docs[sid]),
             "vps.robotics.example.edu" if sid == "plain" else "vps.lab.localhost") for sid in docs]  # fmt: skip
    dns_server, cfg = _world(rows, registry)
    try:
        res = _discover(cfg, tmp_path)
        allowed = _discover(cfg, tmp_path / "b", policy=Policy(https_only=False))
    finally:
        dns_server.close()
        registry.close()
    assert [s.service_id for s in res.services] == ["local"]
    assert {d.name: d.reason for d in res.dropped}["plain"].startswith("policy: plain-http endpoint")
    assert sorted(s.service_id for s in allowed.services) == ["local", "plain"]


def test_an_endless_http_discovery_answer_is_cut(tmp_path) -> None:
    """Beyond the DNS bound the client asks the registry over HTTP; an answer of any size used to
    be read whole. It is cut just past MAX_DISCOVERY_BYTES and reported as a failed fallback."""
    sent = {"bytes": 0}

    def huge(handler, body):
        handler.send_response(200)
        handler.send_header("Content-Type", "application/json")
        handler.end_headers()
        handler.wfile.write(b'{"method": "spatial", "precision": 7, "query_cells": 0, "services": [')
        row = b'{"service_id": "x", "organization": "o", "manifest_url": "u", "manifest_sha256": null, ' \
              b'"manifest_version": 1, "host": "h", "port": 1},' * 100  # fmt: skip
        try:
            for _ in range(50_000):  # ~650 MB if read to the end
                handler.wfile.write(row)
                sent["bytes"] += len(row)
        except (BrokenPipeError, ConnectionResetError):
            pass
        return None

    registry = HttpServer({("GET", "/v1/discover"): huge})
    dns_server, cfg = _world([], registry)
    try:
        res = _discover(cfg, tmp_path, radius=5000.0)  # beyond the DNS bound: the HTTP fallback
    finally:
        dns_server.close()
        registry.close()
    assert res.services == [] and any("HTTP discovery failed" in n for n in res.notes), res.notes
    assert sent["bytes"] < 50 * MAX_DISCOVERY_BYTES  # the client hung up long before the end


def test_an_endless_manifest_is_cut_at_the_cap(tmp_path) -> None:
    """A manifest URL under the pinned registry that never stops sending (a compromised or buggy
    front): the client stops reading one byte past MAX_MANIFEST_BYTES and drops that service as
    too_large; the other service of the same answer is found."""
    from openflame.client.discovery import MAX_MANIFEST_BYTES

    good = sign_manifest(service_manifest("lab-a", "robotics.example.edu", room_polygon(-79.94380)), [REG])
    sent = {"bytes": 0}

    def manifest(handler, body):
        if handler.path.endswith("/lab-a"):
            return 200, "application/json", good
        handler.send_response(200)
        handler.send_header("Content-Type", "application/json")
        handler.end_headers()
        try:
            handler.wfile.write(b'{"signed": {"service_id": "')
            for _ in range(20_000):  # ~330 MB if read to the end
                handler.wfile.write(b"x" * 16384)
                sent["bytes"] += 16384
        except (BrokenPipeError, ConnectionResetError):
            pass
        return None

    registry = HttpServer({("GET", "/v1/manifests/"): manifest})
    rows = [
        ("lab-a", f"{registry.url}/v1/manifests/lab-a", manifest_digest(good), "vps.robotics.example.edu"),
        ("big", f"{registry.url}/v1/manifests/big", "cd" * 32, "vps.robotics.example.edu"),
    ]
    dns_server, cfg = _world(rows, registry)
    try:
        res = _discover(cfg, tmp_path)
    finally:
        dns_server.close()
        registry.close()
    assert [s.service_id for s in res.services] == ["lab-a"]
    assert {d.name: d.reason for d in res.dropped} == {"big": "too_large"}, res.dropped
    assert sent["bytes"] < 100 * MAX_MANIFEST_BYTES  # the client hung up long before the end
