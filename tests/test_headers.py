"""Every answer's security headers, route by route, on the registry, the node and the DoH front
(docs/security.md "Headers").

Each server's own route table (FastAPI's ``app.routes``: every path and method, the ones left out
of the OpenAPI document included) is walked with a request that has no credentials and junk path
parameters, so each route answers whatever it answers (mostly 401, 404, 422; some 200); besides,
the answers no route writes: an unknown path, a method not allowed, a body over the limit, a
CORS preflight, the rate limit's 429, the node's 503 when it is busy. Every one must carry
``X-Content-Type-Options: nosniff`` and a ``Cache-Control``; the answers that hand out a new token
``Cache-Control: no-store``. ``/docs`` and ``/redoc`` are not served (they load scripts from a
CDN) unless the setting turns them on. The DoH front (real CoreDNS, the slim build) is asked with
every method and every refusal it has.
"""

from __future__ import annotations

import ssl
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute
from starlette.routing import Mount, Route
from starlette.testclient import TestClient

JUNK = {"slug": "no-such-org", "token_id": "tok_nonexistent", "name": "x", "service_id": "no-such-svc",
        "keyid": "0" * 64, "domain": "example.invalid", "waypoint_id": "wp-none", "path": "x"}  # fmt: skip


def routes_of(app: Any) -> list[tuple[str, str]]:
    """(method, path with its parameters filled) for every route of the app's table (routers
    included by ``include_router`` are walked into); checked against the OpenAPI document, so a
    route cannot be missed."""
    out: list[tuple[str, str]] = []
    raw: set[tuple[str, str]] = set()

    def visit(routes: list[Any], prefix: str) -> None:
        for r in routes:
            if hasattr(r, "original_router"):  # FastAPI's included router
                visit(r.original_router.routes, prefix + r.include_context.prefix)
            elif isinstance(r, (APIRoute, Route)) and not isinstance(r, Mount):
                path = prefix + r.path
                for m in sorted(r.methods or {"GET"}):
                    if m != "HEAD":
                        raw.add((m, path))
                for p in r.param_convertors:
                    path = path.replace("{" + p + "}", JUNK.get(p, "x")).replace("{" + p + ":path}", "x")
                out.extend((m, path) for m in sorted(r.methods or {"GET"}) if m != "HEAD")

    visit(app.routes, "")
    documented = {(m.upper(), p) for p, ops in app.openapi()["paths"].items() for m in ops}
    assert documented <= raw, documented - raw
    return out


def assert_headers(r: httpx.Response, what: str, busy: bool = False) -> None:
    assert r.headers.get("x-content-type-options") == "nosniff", (what, r.status_code, dict(r.headers))
    assert r.headers.get("cache-control"), (what, r.status_code, dict(r.headers))
    assert r.status_code < 500 or (busy and r.status_code == 503), (what, r.status_code, r.text[:300])


def walk(c: TestClient, app: Any, extra_headers: dict[str, str] | None = None) -> dict[int, int]:
    seen: dict[int, int] = {}
    for method, path in routes_of(app):
        r = c.request(method, path, headers=extra_headers or {}, json={} if method in ("POST", "PUT") else None)
        assert_headers(r, f"{method} {path}")
        seen[r.status_code] = seen.get(r.status_code, 0) + 1
    return seen


def common_refusals(c: TestClient, limit: int) -> None:
    for method, path, kw in [
        ("GET", "/no/such/route", {}),
        ("DELETE", "/openapi.json", {}),
        ("POST", "/v1/localize" if limit else "/v1/admin/organizations", {"content": b"x" * (limit + 1)}),
        ("OPTIONS", "/v1/localize", {"headers": {"Origin": "https://app.example",
                                                 "Access-Control-Request-Method": "POST"}}),
        ("GET", "/openapi.json", {}),
    ]:  # fmt: skip
        assert_headers(c.request(method, path, **kw), f"{method} {path}")


# ----------------------------------------------------------------------------- the registry


@pytest.fixture
def registry(tmp_path: Path) -> Iterator[tuple[TestClient, Any, Any]]:
    from openflame.registry.api import create_app
    from openflame.registry.db import migrate
    from openflame.registry.settings import RegistrySettings
    from openflame.registry.store import RegistryStore

    settings = RegistrySettings(
        data_dir=tmp_path / "registry", apex="vps.test.openflame.example",
        public_url="http://registry.test.openflame.example", burst_per_address=10_000, rate_per_address=10_000,
    )  # fmt: skip
    store = RegistryStore(settings)
    migrate(store.engine)
    app = create_app(settings, store)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c, app, store
    store.close()


def test_every_registry_answer_has_nosniff_and_a_cache_policy(registry):
    from openflame.testbed.onboarding import admin

    c, app, store = registry
    seen = walk(c, app)
    assert len(routes_of(app)) >= 25 and {200, 401, 404} <= set(seen), seen
    common_refusals(c, 0)
    big = c.post("/v1/admin/organizations", content=b"x" * (2 << 20), headers={"Content-Type": "application/json"})
    assert big.status_code == 413
    assert_headers(big, "413")
    # With an operator's token, the routes answer their real answers (201, 200, 404...).
    adm = admin(store)
    walk(c, app, adm)
    r = c.post("/v1/admin/organizations", json={"slug": "acme", "name": "Acme"}, headers=adm)
    assert r.status_code == 201
    # The answers that carry a new token: never stored.
    r = c.post("/v1/admin/organizations/acme/tokens", json={"scopes": ["read", "write"]}, headers=adm)
    assert r.status_code == 201 and r.headers["cache-control"] == "no-store", r.headers
    org = {"Authorization": f"Bearer {r.json()['token']}"}
    r = c.post("/v1/org/tokens", json={"scopes": ["read"]}, headers=org)
    assert r.status_code == 201 and r.headers["cache-control"] == "no-store", r.headers
    walk(c, app, org)
    # No Swagger UI or ReDoc from a CDN unless the operator asks for them.
    assert c.get("/docs").status_code == 404 and c.get("/redoc").status_code == 404
    assert c.get("/openapi.json").status_code == 200


def test_the_registry_rate_limit_answer_has_the_headers(tmp_path: Path):
    from openflame.registry.api import create_app
    from openflame.registry.db import migrate
    from openflame.registry.settings import RegistrySettings
    from openflame.registry.store import RegistryStore

    settings = RegistrySettings(
        data_dir=tmp_path / "r", apex="vps.test.openflame.example", public_url="http://r.test.openflame.example",
        burst_per_address=2, rate_per_address=0.01, api_docs=True,
    )  # fmt: skip
    store = RegistryStore(settings)
    migrate(store.engine)
    with TestClient(create_app(settings, store), raise_server_exceptions=False) as c:
        got = [c.get("/v1/org/tokens") for _ in range(4)]
        assert got[-1].status_code == 429 and got[-1].headers.get("retry-after")
        for r in got:
            assert_headers(r, str(r.status_code))
    store.close()
    # api_docs = true serves them (from FastAPI's CDN links: the operator's choice).
    with TestClient(create_app(settings, RegistryStore(settings)), raise_server_exceptions=False) as c:
        page = c.get("/docs")
        assert page.status_code == 200 and "swagger" in page.text.lower()
        assert_headers(page, "/docs")


# ----------------------------------------------------------------------------- the node


@pytest.fixture(scope="module")
def node(demo_maps, tmp_path_factory) -> Iterator[tuple[TestClient, Any]]:
    from openflame.node.config import NodeSettings
    from openflame.node.server import create_app

    tmp = tmp_path_factory.mktemp("node-headers")
    lab = sorted(demo_maps)[0]
    settings = NodeSettings.model_validate({
        "map": str(demo_maps[lab]), "service_id": "hdr-node", "max_inflight": 1, "max_queued": 0,
        "waypoints": {"file": str(tmp / "wp.json")},
    })  # fmt: skip
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c, app


def test_every_node_answer_has_nosniff_and_a_cache_policy(node):
    c, app = node
    seen = walk(c, app)
    assert len(routes_of(app)) >= 10 and 200 in seen, seen
    common_refusals(c, 20 << 20)
    walk(c, app, {"Authorization": "Bearer not-a-token"})
    assert c.get("/docs").status_code == 404 and c.get("/redoc").status_code == 404
    # The page and its assets: their own cache policy, the CSP without 'unsafe-inline'.
    page = c.get("/")
    if page.status_code == 200:
        csp = page.headers["content-security-policy"]
        assert "unsafe-inline" not in csp and "style-src 'self';" in csp, csp


def test_the_node_busy_answer_has_the_headers(node):
    """The 503 of admission control (max_inflight 1, no queue): the place is taken by hand."""
    import asyncio

    c, app = node
    adm = app.state.admission
    key = "address:testclient"
    asyncio.run(adm.enter(key))
    try:
        r = c.post("/v1/localize", files={"image": ("q.jpg", b"\xff\xd8", "image/jpeg")}, data={"request": "{}"})
    finally:
        adm.running -= 1  # the place taken above (not through leave: no event loop to hand it on)
        adm.by_client.pop(key, None)
        adm.not_before.clear()  # the refusal's Retry-After, for the tests that follow
    assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1, (r.status_code, r.text)
    assert r.json()["error"] == "busy"
    assert_headers(r, "503", busy=True)


# ----------------------------------------------------------------------------- the DoH front


@pytest.fixture(scope="module")
def doh(tmp_path_factory) -> Iterator[tuple[str, Path]]:
    from openflame.common.processes import free_port
    from openflame.dns.coredns import CoreDnsServer, CorefileOptions, DohOptions, build_coredns
    from openflame.dns.settings import DnsSettings
    from openflame.dns.tlscert import ensure_local_cert
    from openflame.dns.zones import ZonePublisher
    from openflame.protocol.publication import PublishedSet

    base = tmp_path_factory.mktemp("doh-headers")
    cert, key = ensure_local_cert(base / "tls")
    publisher = ZonePublisher(base / "zones", DnsSettings(
        apex="vps.test.openflame.example",
        nameservers=[{"name": "ns1.vps.test.openflame.example", "addresses": ["127.0.0.1"]}],
    ))
    publisher.publish(PublishedSet("vps.test.openflame.example", 1, ()))
    port, doh_port = free_port(), free_port()
    opts = CorefileOptions(
        base / "zones", publisher.origins(), port, reload="200ms",
        doh=DohOptions(f"127.0.0.1:{doh_port}", cert, key, ("https://app.example",)),
    )  # fmt: skip
    server = CoreDnsServer(opts, binary=build_coredns(log=lambda m: None), workdir=base / "run").start()
    try:
        yield f"https://127.0.0.1:{doh_port}", cert
    finally:
        server.stop()


def test_every_doh_front_answer_has_nosniff(doh):
    import base64

    import dns.message

    url, cert = doh
    q = dns.message.make_query("vps.test.openflame.example.", "SOA")
    q.id = 0
    wire = q.to_wire()
    b64 = base64.urlsafe_b64encode(wire).rstrip(b"=").decode()
    ok = {"Content-Type": "application/dns-message"}
    cases = [
        ("GET", f"/dns-query?dns={b64}", {}, None, 200),
        ("POST", "/dns-query", ok, wire, 200),
        ("OPTIONS", "/dns-query", {"Origin": "https://app.example", "Access-Control-Request-Method": "GET"}, None, 204),
        ("GET", "/dns-query", {"Origin": "https://evil.example"}, None, 403),
        ("GET", "/dns-query", {}, None, 400),
        ("GET", "/dns-query?dns=!!!", {}, None, 400),
        ("POST", "/dns-query", {"Content-Type": "text/plain"}, wire, 415),
        ("POST", "/dns-query", ok, b"\x00" * 70000, 413),
        ("POST", "/dns-query", ok, b"junk", 400),
        ("PUT", "/dns-query", {}, b"", 405),
        ("GET", "/", {}, None, 404),
    ]  # fmt: skip
    with httpx.Client(verify=ssl.create_default_context(cafile=str(cert)), timeout=5) as c:
        for method, path, headers, body, status in cases:
            r = c.request(method, url + path, headers=headers, content=body)
            assert r.status_code == status, (method, path, r.status_code, r.text)
            assert r.headers.get("x-content-type-options") == "nosniff", (method, path, dict(r.headers))
