"""Hostile organizations against the registry (docs/security.md), each the way an attacker would come:
real servers on loopback that trickle, never end, redirect, or sit on addresses the registry
must never reach."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import pytest

from openflame.testbed.onboarding import admin, bearer, enroll, make_org, prove_domain_dns, spec
from openflame.testbed.processes import RegistryProcess

from . import hostile


def _add(client, h, domain: str, method: str = "http-01") -> str:
    r = client.post("/v1/org/domains", json={"name": domain, "method": method}, headers=h)
    assert r.status_code == 201, r.text
    return r.json()["challenge"]["body" if method == "http-01" else "value"]


@pytest.mark.parametrize("address", ["127.0.0.1", "169.254.169.254", "10.1.2.3", "::1", "100.64.0.1"])
def test_http01_never_reaches_a_non_public_address(client, store, settings, dns_server, address):
    """Finding 17.1: an organization names a domain that resolves to the registry's own network."""
    bystander = hostile.RawServer(hostile.answer(b"internal"))
    try:
        dns_server.addresses["evil.example.org"] = [address]
        h = make_org(client, admin(store), "mallory")
        _add(client, h, "evil.example.org")
        r = client.post("/v1/org/domains/evil.example.org/verify", headers=h)
        assert r.status_code == 409 and r.json()["error"] == "challenge_failed"
        msg = r.json()["message"]
        # Generic words only: nothing that tells open from closed, or which address was tried.
        assert address not in msg and "refused" not in msg and "HTTP" not in msg and "timed" not in msg
        assert bystander.connections == 0
    finally:
        bystander.close()


def test_http01_trickling_server_is_cut_at_one_deadline(client, store, settings):
    trickler = hostile.RawServer(hostile.trickle(every_s=1.0))
    try:
        settings.challenge_http_overrides = {"slow.example.org": trickler.url}
        h = make_org(client, admin(store), "slow")
        _add(client, h, "slow.example.org")
        t0 = time.monotonic()
        r = client.post("/v1/org/domains/slow.example.org/verify", headers=h)
        took = time.monotonic() - t0
        assert r.status_code == 409 and r.json()["error"] == "challenge_failed"
        assert 4.0 < took < 7.0, took  # the 5 s deadline covers the whole exchange, not each read
    finally:
        trickler.close()


def test_http01_endless_body_and_redirects_are_refused(client, store, settings):
    endless, bystander = hostile.RawServer(hostile.endless), hostile.RawServer(hostile.answer(b"x"))
    redirector = hostile.RawServer(hostile.redirect_to(bystander.url + "/.well-known/openflame-challenge/x"))
    try:
        settings.challenge_http_overrides = {"big.example.org": endless.url, "hop.example.org": redirector.url}
        h = make_org(client, admin(store), "big")
        for domain in ("big.example.org", "hop.example.org"):
            _add(client, h, domain)
            t0 = time.monotonic()
            r = client.post(f"/v1/org/domains/{domain}/verify", headers=h)
            assert r.status_code == 409 and time.monotonic() - t0 < 5.0, r.text
        assert bystander.connections == 0  # the redirect was not followed
    finally:
        for s in (endless, bystander, redirector):
            s.close()


def test_http01_proves_the_exact_host_and_dns01_the_subdomains(client, store, settings, dns_server, web_server):
    settings.challenge_http_overrides = {"lab.example.net": web_server.url}
    h = make_org(client, admin(store), "lab")
    web_server.tokens.add(_add(client, h, "lab.example.net"))
    r = client.post("/v1/org/domains/lab.example.net/verify", headers=h)
    assert r.status_code == 200 and r.json()["covers"] == "this host only"
    key = enroll(client, h)
    sub = spec("sub", "x.lab.example.net")  # endpoint vps.x.lab.example.net: under, not the host
    r = client.put("/v1/org/services/sub", json=sub, headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 403 and r.json()["error"] == "domain_not_verified", r.text
    exact = spec("exact", "lab.example.net", endpoint_url="https://lab.example.net/")
    r = client.put("/v1/org/services/exact", json=exact, headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 200, r.text
    # dns-01 on the parent covers the names under it.
    prove_domain_dns(client, h, dns_server, "example.net")
    r = client.put("/v1/org/services/sub", json=sub, headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 200, r.text


def test_forty_trickling_verifications_leave_health_answering(tmp_path, dns_server):
    """Finding 17.1's load: 40 verify calls against servers that trickle must not starve the
    registry; /health keeps answering in under a second while they run."""
    trickler = hostile.RawServer(hostile.trickle(every_s=2.0))
    domains = [f"d{i}.slow.example.org" for i in range(40)]
    reg = RegistryProcess(
        tmp_path / "reg", None, dns_server.address,
        challenge_http_overrides=json.dumps({d: trickler.url for d in domains}), rate_per_org="0", rate_per_address="0",
    )  # fmt: skip
    try:
        org = reg.cli("org", "create", "slow", "Slow Org")
        h = bearer(org["token"])
        reg.start()

        async def go() -> tuple[list[int], list[float]]:
            async with httpx.AsyncClient(base_url=reg.url, timeout=30) as c:
                for d in domains:
                    r = await c.post("/v1/org/domains", json={"name": d, "method": "http-01"}, headers=h)
                    assert r.status_code == 201, r.text
                calls = [asyncio.create_task(c.post(f"/v1/org/domains/{d}/verify", headers=h)) for d in domains]
                await asyncio.sleep(1.0)  # every call is now waiting on the trickler
                health = []
                for _ in range(5):
                    t0 = time.monotonic()
                    assert (await c.get("/health")).status_code == 200
                    health.append(time.monotonic() - t0)
                    await asyncio.sleep(0.3)
                done = await asyncio.gather(*calls)
                return [r.status_code for r in done], health

        statuses, health = asyncio.run(go())
        assert max(health) < 1.0, health  # before the fix, the first probe took 45 s
        assert statuses == [409] * 40
        assert trickler.connections >= 40
    finally:
        reg.stop()
        trickler.close()


def test_the_guarded_fetcher_connects_only_to_the_address_it_checked(dns_server):
    """The fetcher itself: non-public addresses are refused before any connection, whether named
    by IP or by a host name that resolves there; allowed, it connects to that address."""
    from openflame.registry.safefetch import FetchFailed, fetch, is_public

    bystander = hostile.RawServer(hostile.answer(b"secret"))
    try:
        dns_server.addresses["rebind.example.org"] = ["127.0.0.1"]
        for url in (f"http://127.0.0.1:{bystander.port}/", f"http://rebind.example.org:{bystander.port}/"):
            with pytest.raises(FetchFailed) as e:
                asyncio.run(fetch(url, resolvers=[dns_server.address]))
            assert e.value.reason == "refused"
        assert bystander.connections == 0
        got = asyncio.run(
            fetch(f"http://rebind.example.org:{bystander.port}/", resolvers=[dns_server.address], allow_private=True)
        )
        assert got.status == 200 and got.body == b"secret" and got.address == "127.0.0.1"
        assert bystander.connections == 1
    finally:
        bystander.close()
    assert is_public("93.184.216.34") and is_public("2001:4860:4860::8888")
    assert not any(map(is_public, ["10.0.0.1", "172.16.0.1", "192.168.1.1", "169.254.169.254", "100.64.0.1",
                                   "::ffff:127.0.0.1", "fc00::1", "fe80::1", "224.0.0.1", "0.0.0.0"]))  # fmt: skip


def _published(settings) -> set[str]:
    import pathlib

    p = pathlib.Path(settings.data_dir) / "published.json"
    return {s["service_id"] for s in json.loads(p.read_text())["services"]} if p.exists() else set()


def _wait(pred, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError("condition not reached")


def test_a_revoked_node_key_leaves_every_manifest_it_was_in(client, store, settings, dns_server):
    """Finding 17.5: after revocation, no manifest names the key, and re-signing does not bring it back."""
    from openflame.testbed.onboarding import node_request

    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cs.cmu.edu")
    key = enroll(client, h)
    for i, sid in enumerate(("lab-a", "lab-b")):
        body = spec(sid, "cs.cmu.edu", lon=-79.9436 + 0.0001 * i)
        r, _ = node_request(client, key, settings.apex, "register", sid, body)
        assert r.status_code == 200, r.text
    _wait(lambda: {"lab-a", "lab-b"} <= _published(settings))
    assert client.delete(f"/v1/org/node-keys/{key.keyid}", headers=h).status_code == 204
    assert client.get("/v1/manifests/lab-a").status_code == 404
    client.app.state.worker.notify()
    _wait(lambda: not ({"lab-a", "lab-b"} & _published(settings)))
    assert client.get("/v1/discover", params={"lat": 40.4433, "lon": -79.9436, "radius": 50}).json()["services"] == []
    # The revoked key can no longer register or renew; a manifest refresh does not re-sign with it.
    r, _ = node_request(client, key, settings.apex, "register", "lab-a", spec("lab-a", "cs.cmu.edu"))
    assert r.status_code == 401 and r.json()["error"] == "unknown_key"
    store.refresh_manifests(all_services=True)
    assert client.get("/v1/manifests/lab-a").status_code == 404
    # A new key brings the service back, at a higher version, naming the new key only.
    new = enroll(client, h)
    r, _ = node_request(client, new, settings.apex, "register", "lab-a", spec("lab-a", "cs.cmu.edu"))
    assert r.status_code == 200 and r.json()["service"]["version"] >= 2
    doc = json.loads(client.get("/v1/manifests/lab-a").content)
    assert doc["signed"]["node_key"]["keyval"]["public"] == new.public_key.public_hex


def test_a_manifest_no_client_accepts_is_never_signed(client, store, settings, dns_server):
    """Finding 17.7: 4,095 vertices gave a 161 KB manifest over the clients' 64 KiB cap."""
    from openflame.testbed.samples import star_polygon

    h = make_org(client, admin(store), "big")
    prove_domain_dns(client, h, dns_server, "big.example.org")
    key = enroll(client, h)
    poly = star_polygon(40.4433, -79.9436, [20.0 + (i % 7) for i in range(4095)], 0.0)
    body = spec("huge", "big.example.org")
    body["coverage"]["geometry"] = {"type": "Polygon", "coordinates": [[list(p) for p in poly.exterior.coords]]}
    r = client.put("/v1/org/services/huge", json=body, headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 422 and r.json()["error"] == "manifest_too_large", r.text[:300]
    assert client.get("/v1/org/services/huge", headers=h).status_code == 404  # nothing half-written


def test_deeply_nested_json_is_a_clean_refusal(client):
    """Finding 17.8: '[' * 50000 to the unauthenticated node endpoint was a 500 with a traceback."""
    for body in (b"[" * 50000, b'{"signed": ' * 10000):
        r = client.post("/v1/nodes/requests", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["error"] == "malformed", r.text[:200]


def test_a_flood_from_one_address_is_limited_while_another_is_served(tmp_path, dns_server):
    """Finding 17.6: no rate limit anywhere. One address floods discovery; it gets 429 with
    Retry-After, and another address is served normally at the same time."""
    reg = RegistryProcess(tmp_path / "reg", None, dns_server.address, rate_per_address="5", burst_per_address="10")
    try:
        reg.cli("init")
        reg.start()
        params = {"lat": 40.4433, "lon": -79.9436, "radius": 30}

        async def go() -> tuple[list[httpx.Response], list[int]]:
            flood = httpx.AsyncClient(base_url=reg.url, transport=httpx.AsyncHTTPTransport(local_address="127.0.0.2"))
            other = httpx.AsyncClient(base_url=reg.url, transport=httpx.AsyncHTTPTransport(local_address="127.0.0.3"))
            async with flood, other:
                flooded = await asyncio.gather(*(flood.get("/v1/discover", params=params) for _ in range(60)))
                served = [(await other.get("/v1/discover", params=params)).status_code for _ in range(5)]
            return list(flooded), served

        flooded, served = asyncio.run(go())
        codes = [r.status_code for r in flooded]
        assert codes.count(200) <= 12 and codes.count(429) >= 45, codes
        limited = next(r for r in flooded if r.status_code == 429)
        assert int(limited.headers["retry-after"]) >= 1 and limited.json()["error"] == "rate_limited"
        assert served == [200] * 5
    finally:
        reg.stop()


def test_one_organization_bursting_does_not_slow_another(client, store, dns_server):
    client.app.state.org_buckets.rate, client.app.state.org_buckets.burst = 1.0, 5.0
    ha = make_org(client, admin(store), "greedy")
    hb = make_org(client, admin(store), "calm")
    greedy = [client.get("/v1/org/domains", headers=ha).status_code for _ in range(20)]
    assert greedy.count(429) >= 10
    assert client.get("/v1/org/domains", headers=hb).status_code == 200


def test_services_per_organization_are_capped(client, store, settings, dns_server):
    settings.max_services_per_org = 2
    h = make_org(client, admin(store), "many")
    prove_domain_dns(client, h, dns_server, "many.example.org")
    key = enroll(client, h)
    for i in range(3):
        body = spec(f"room-{i}", "many.example.org", lon=-79.9436 + 0.0002 * i)
        r = client.put(f"/v1/org/services/room-{i}", json=body, headers=h, params={"node_keyid": key.keyid})
        assert r.status_code == (200 if i < 2 else 409), r.text
    assert r.json()["error"] == "too_many_services"


def test_discovery_beyond_the_dns_bound_never_revalidates_coverages(client, store, settings, dns_server, monkeypatch):
    """Finding 17.6: unauthenticated discovery with a radius over the DNS bound re-validated every
    candidate's stored coverage (9.2 s for 21 large polygons). It now uses the geometry stored at
    registration, so no request can make the registry parse a coverage again."""
    from openflame.protocol.registration import ServiceSpec
    from openflame.testbed.samples import star_polygon

    h = make_org(client, admin(store), "wide")
    prove_domain_dns(client, h, dns_server, "wide.example.org")
    key = enroll(client, h)
    for i in range(5):
        poly = star_polygon(40.4433, -79.9436 + 0.001 * i, [30.0 + (j % 5) for j in range(600)], 0.0)
        body = spec(f"w{i}", "wide.example.org")
        body["coverage"]["geometry"] = {"type": "Polygon", "coordinates": [[list(p) for p in poly.exterior.coords]]}
        r = client.put(f"/v1/org/services/w{i}", json=body, headers=h, params={"node_keyid": key.keyid})
        assert r.status_code == 200, r.text[:200]
    calls = {"n": 0}
    original = ServiceSpec.model_validate_json.__func__

    def counting(cls, *a, **kw):
        calls["n"] += 1
        return original(cls, *a, **kw)

    monkeypatch.setattr(ServiceSpec, "model_validate_json", classmethod(counting))
    r = client.get("/v1/discover", params={"lat": 40.4433, "lon": -79.9436, "radius": 6000})
    assert r.status_code == 200 and r.json()["method"] == "spatial"
    assert sorted(s["service_id"] for s in r.json()["services"]) == [f"w{i}" for i in range(5)]
    assert calls["n"] == 0


@pytest.mark.parametrize("backend", ["sqlite"])
def test_the_database_and_its_journal_are_private(backend, client, store, settings):
    """Finding 17.10: registry.db and its WAL files were created 0644 (token hashes, keys' metadata)."""
    import stat

    make_org(client, admin(store), "cmu")  # a write: the WAL and SHM files exist now
    files = [p for p in settings.data_dir.iterdir() if p.name.startswith("registry.db")]
    assert {p.name for p in files} >= {"registry.db", "registry.db-wal"}
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, (p.name, oct(p.stat().st_mode))
    assert stat.S_IMODE(settings.data_dir.stat().st_mode) == 0o700
    keys = [p for p in (settings.data_dir / "keys").iterdir() if p.is_file()]  # the signing key and keys.json
    assert {p.suffix for p in keys} >= {".pem", ".json"}
    for p in keys:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, (p.name, oct(p.stat().st_mode))


def test_http01_failures_read_alike_so_verify_is_no_port_scanner(client, store, settings):
    """Finding 17.1: 'answered HTTP 302', 'timed out' and connection errors told an organization
    what listens where. A closed port, a redirect, a 404, an endless body and a wrong token now
    all give the same words; the details go to the log only."""
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        closed = f"http://127.0.0.1:{s.getsockname()[1]}"
    servers = {
        "redirect": hostile.RawServer(hostile.redirect_to("http://127.0.0.1:1/")),
        "missing": hostile.RawServer(lambda c, _s: c.sendall(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n")),
        "endless": hostile.RawServer(hostile.endless),
        "wrong": hostile.RawServer(hostile.answer(b"not the token")),
    }
    try:
        urls = {"closed": closed, **{k: v.url for k, v in servers.items()}}
        settings.challenge_http_overrides = {f"{k}.example.org": u for k, u in urls.items()}
        h = make_org(client, admin(store), "scanner")
        messages = set()
        for kind in urls:
            domain = f"{kind}.example.org"
            token = _add(client, h, domain)
            r = client.post(f"/v1/org/domains/{domain}/verify", headers=h)
            assert r.status_code == 409 and r.json()["error"] == "challenge_failed", (kind, r.text)
            messages.add(r.json()["message"].replace(domain, "D").replace(token, "T"))
        assert messages == {"the challenge token was not found at https://D/.well-known/openflame-challenge/T"}
    finally:
        for s in servers.values():
            s.close()


def test_a_domain_proof_is_rechecked_and_lapses_with_notice(client, store, settings, dns_server, clock, caplog):
    """Finding 17.10: a proof was never checked again, so an organization that lost its domain
    kept publishing under it. Rechecked on a schedule, a failing proof turns 'lapsing' (the
    organization sees when it lapses), then 'lapsed': the services under it leave, and may not
    come back until the domain is proven again."""
    from openflame.registry.challenges import dns_record_name

    settings.lease_seconds, settings.domain_recheck_seconds, settings.domain_grace_seconds = 3600, 100, 150
    h = make_org(client, admin(store), "lost")
    prove_domain_dns(client, h, dns_server, "lost.example.org")
    key = enroll(client, h)

    def register():  # the organization's registration (a node's signed one uses the wall clock)
        body = spec("hall", "lost.example.org")
        return client.put("/v1/org/services/hall", json=body, headers=h, params={"node_keyid": key.keyid})

    r = register()
    assert r.status_code == 200, r.text
    _wait(lambda: "hall" in _published(settings))
    proof = dns_server.records.pop(dns_record_name("lost.example.org"))  # the domain changed hands

    def status() -> dict:
        (d,) = client.get("/v1/org/domains", headers=h).json()
        return d

    clock.advance(101)  # the recheck thread (every sweep_seconds) finds the proof due, and failing
    _wait(lambda: status()["status"] == "lapsing")
    assert status()["lapses_at"] is not None
    assert any("recheck failed" in rec.getMessage() for rec in caplog.records)
    assert client.get("/v1/manifests/hall").status_code == 200  # the grace: still published
    clock.advance(101)  # checked again, still failing, inside the grace
    _wait(lambda: status()["checked_at"] is not None and status()["checked_at"] >= clock() - 1)
    assert status()["status"] == "lapsing"
    clock.advance(101)  # past lapses_at
    _wait(lambda: status()["status"] == "lapsed")
    assert client.get("/v1/manifests/hall").status_code == 404
    _wait(lambda: "hall" not in _published(settings))
    store.refresh_manifests(all_services=True)  # a re-sign does not bring it back
    assert client.get("/v1/manifests/hall").status_code == 404
    r = register()
    assert r.status_code == 403 and r.json()["error"] == "domain_not_verified", r.text
    # Proven again: the service may register and is published.
    dns_server.records[dns_record_name("lost.example.org")] = proof
    assert client.post("/v1/org/domains/lost.example.org/verify", headers=h).json()["status"] == "verified"
    r = register()
    assert r.status_code == 200, r.text
    _wait(lambda: "hall" in _published(settings))


def test_operator_and_organization_tokens_are_compared_in_constant_time(client, store, settings, monkeypatch):
    """Finding 17.10: the operator token's hash was compared with '=='. Timing is not measured
    here; the test checks that every token check goes through hmac.compare_digest."""
    import hmac

    from openflame.registry.routes import deps
    from openflame.registry.store import orgs
    from openflame.registry.store.base import hash_secret

    seen: list[tuple[str, str]] = []
    original = hmac.compare_digest

    def recording(a, b):
        seen.append((a, b))
        return original(a, b)

    monkeypatch.setattr(deps.hmac, "compare_digest", recording)
    settings.admin_token_hash = hash_secret("operator-secret")
    assert client.get("/v1/admin/organizations", headers=bearer("operator-secret")).status_code == 200
    assert (hash_secret("operator-secret"), settings.admin_token_hash) in seen
    seen.clear()
    assert client.get("/v1/admin/organizations", headers=bearer("operator-guess")).status_code == 401
    assert seen and all(a != b for a, b in seen)
    org = make_org(client, admin(store), "timing")
    token = org["Authorization"].removeprefix("Bearer ")
    seen.clear()
    wrong = token[:-1] + ("A" if token[-1] != "A" else "B")  # the right id, a wrong secret
    assert client.get("/v1/org/domains", headers=bearer(wrong)).status_code == 401
    assert len(seen) == 2  # the guess met the stored hash, then the operator's, in compare_digest
    assert orgs.hmac is deps.hmac


def test_a_forged_x_forwarded_for_does_not_dodge_the_limit(settings, store):
    """A client that is no trusted proxy cannot pick its own address: a flood whose every request
    names a new X-Forwarded-For address is limited as one address. Behind a trusted proxy the
    last hop names the client, so two clients behind it are limited apart."""
    from fastapi.testclient import TestClient

    from openflame.registry.api import create_app
    from openflame.registry.ratelimit import client_address

    settings.rate_per_address, settings.burst_per_address = 1.0, 5.0
    with TestClient(create_app(settings, store), raise_server_exceptions=False) as c:  # peer: "testclient"
        codes = [c.get("/v1/discover", params={"lat": 40.44, "lon": -79.94, "radius": 30},
                       headers={"X-Forwarded-For": f"198.51.100.{i}"}).status_code for i in range(20)]  # fmt: skip
    assert codes.count(429) >= 14, codes
    settings.trusted_proxies = ["testclient"]
    with TestClient(create_app(settings, store), raise_server_exceptions=False) as c:

        def ask(xff: str) -> int:
            return c.get("/v1/discover", params={"lat": 40.44, "lon": -79.94, "radius": 30},
                         headers={"X-Forwarded-For": xff}).status_code  # fmt: skip

        flooded = [ask("203.0.113.1, 198.51.100.7") for _ in range(20)]  # spoofed first hop, real last
        assert flooded.count(429) >= 14, flooded
        assert ask("198.51.100.8") == 200  # another client behind the same proxy
    scope = {"client": ("192.0.2.9", 1234), "headers": [(b"x-forwarded-for", b"10.0.0.1")]}
    assert client_address(scope, frozenset()) == "192.0.2.9"
    assert client_address(scope, frozenset({"192.0.2.9"})) == "10.0.0.1"
