"""The full registry lifecycle through the HTTP API, on both backends."""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime, timedelta

from openflame.protocol import covering
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import ManifestRejected, ManifestVerifier
from openflame.testbed.onboarding import admin, enroll, make_org, node_request, prove_domain_dns, spec


def published(settings) -> dict:
    path = settings.data_dir / "published.json"
    return json.loads(path.read_text()) if path.exists() else {"services": [], "generation": 0}


def wait_published(settings, pred, timeout: float = 10.0) -> dict:
    end = time.time() + timeout
    while time.time() < end:
        doc = published(settings)
        if pred(doc):
            return doc
        time.sleep(0.05)
    raise AssertionError(f"publication did not converge: {published(settings)}")


def ids(doc: dict) -> set[str]:
    return {s["service_id"] for s in doc["services"]}


def test_full_lifecycle(client, store, settings, dns_server, clock):
    apex = settings.apex
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cs.cmu.edu")
    key = enroll(client, h)

    # Node self-registration, signed by its enrolled key.
    body = spec("lab-a", "cs.cmu.edu")
    r, _ = node_request(client, key, apex, "register", "lab-a", body)
    assert r.status_code == 200, r.text
    svc = r.json()["service"]
    assert svc["live"] and svc["version"] == 1 and svc["cells"] >= 1

    doc = wait_published(settings, lambda d: "lab-a" in ids(d))
    entry = next(s for s in doc["services"] if s["service_id"] == "lab-a")
    geom = __import__("openflame.protocol.coverage", fromlist=["parse_coverage"]).parse_coverage(
        body["coverage"]["geometry"]
    )
    assert entry["cells"] == list(covering.cover_polygon(geom, settings.precision).cells)
    assert entry["host"] == "vps.cs.cmu.edu" and entry["port"] == 443

    # The manifest verifies with the protocol verifier and the registry's published key set.
    keyset = KeySet.from_dict(client.get("/.well-known/openflame/keys.json").json())
    m = client.get("/v1/manifests/lab-a")
    assert m.status_code == 200 and m.headers["etag"] == f'"{entry["manifest_sha256"]}"'
    verifier = ManifestVerifier(keyset, registry=apex)
    ok = verifier.verify(m.content, expected_sha256=entry["manifest_sha256"], expected_service_id="lab-a")
    assert ok.manifest.organization.domain == "cs.cmu.edu"
    assert ok.manifest.node_key.keyval.public == key.public_key.public_hex
    assert client.get("/v1/manifests/lab-a", headers={"If-None-Match": m.headers["etag"]}).status_code == 304

    # HTTP discovery gives the same answer DNS would (the query cells' services).
    d = client.get("/v1/discover", params={"lat": 40.4433, "lon": -79.9436, "radius": 20}).json()
    assert d["method"] == "cells" and [s["service_id"] for s in d["services"]] == ["lab-a"]
    far = client.get("/v1/discover", params={"lat": 40.5, "lon": -79.9, "radius": 20}).json()
    assert far["services"] == []

    # Renewal extends the lease.
    before = client.get("/v1/org/services/lab-a", headers=h).json()["lease_expires_at"]
    clock.advance(5.0)
    r, _ = node_request(client, key, apex, "renew", "lab-a")
    assert r.status_code == 200 and r.json()["service"]["lease_expires_at"] > before

    # Update through the organization API: the version goes up and the covering moves.
    moved = spec("lab-a", "cs.cmu.edu", lat=40.4500, lon=-79.9500)
    r = client.put("/v1/org/services/lab-a", json=moved, headers=h)
    assert r.status_code == 200 and r.json()["version"] == 2
    new = verifier.verify(client.get("/v1/manifests/lab-a").content)
    assert new.manifest.version == 2
    doc = wait_published(settings, lambda d: any(s["manifest_version"] == 2 for s in d["services"]))
    assert client.get("/v1/discover", params={"lat": 40.4433, "lon": -79.9436, "radius": 20}).json()["services"] == []

    # Deregistration (signed): gone from DNS, manifest and discovery.
    r, _ = node_request(client, key, apex, "deregister", "lab-a")
    assert r.status_code == 200
    wait_published(settings, lambda d: "lab-a" not in ids(d))
    assert client.get("/v1/manifests/lab-a").status_code == 404
    # Re-registering continues the version numbers, so caches never see a rollback.
    r, _ = node_request(client, key, apex, "register", "lab-a", body)
    assert r.json()["service"]["version"] == 3
    assert verifier.verify(client.get("/v1/manifests/lab-a").content).manifest.version == 3


def test_lease_lapses_and_leaves_dns(client, store, settings, dns_server, clock):
    h = make_org(client, admin(store), "museum")
    prove_domain_dns(client, h, dns_server, "museum.example.org")
    key = enroll(client, h)
    r, _ = node_request(client, key, settings.apex, "register", "hall", spec("hall", "museum.example.org"))
    assert r.status_code == 200
    wait_published(settings, lambda d: "hall" in ids(d))
    live = client.get("/v1/org/services/hall", headers=h).json()
    clock.advance(live["lease_expires_at"] - clock() + 1.0)  # one second past the lease
    client.app.state.worker.notify()
    wait_published(settings, lambda d: "hall" not in ids(d), timeout=5)
    assert client.get("/v1/manifests/hall").status_code == 404
    assert client.get("/v1/org/services/hall", headers=h).json()["live"] is False
    # Renewing after the lapse brings it back.
    r, _ = node_request(client, key, settings.apex, "renew", "hall")
    assert r.status_code == 200
    wait_published(settings, lambda d: "hall" in ids(d))


def test_http_well_known_challenge(client, store, settings, web_server):
    store.settings.challenge_http_overrides = {"lab.example.net": web_server.url}
    h = make_org(client, admin(store), "lab")
    r = client.post("/v1/org/domains", json={"name": "lab.example.net", "method": "http-01"}, headers=h)
    assert r.status_code == 201
    token = r.json()["challenge"]["body"]
    assert r.json()["challenge"]["url"].endswith(f"/.well-known/openflame-challenge/{token}")
    r = client.post("/v1/org/domains/lab.example.net/verify", headers=h)
    assert r.status_code == 409 and r.json()["error"] == "challenge_failed"  # not served yet
    web_server.tokens.add(token)
    r = client.post("/v1/org/domains/lab.example.net/verify", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "verified"


def test_dns_challenge_wrong_value_refused(client, store, dns_server):
    h = make_org(client, admin(store), "acme")
    r = client.post("/v1/org/domains", json={"name": "acme.example.com"}, headers=h)
    dns_server.records[r.json()["challenge"]["name"]] = ["not-the-token"]
    r = client.post("/v1/org/domains/acme.example.com/verify", headers=h)
    assert r.status_code == 409 and "does not hold" in r.json()["message"]
    assert client.get("/v1/org/domains", headers=h).json()[0]["status"] == "pending"


def test_rotation_keeps_old_manifests_verifiable_in_overlap(client, store, settings, dns_server):
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cmu.edu")
    key = enroll(client, h)
    node_request(client, key, settings.apex, "register", "r1", spec("r1", "cmu.edu"))
    old_doc = client.get("/v1/manifests/r1").content
    old_keyid, new_keyid = store.keys.rotate(overlap_seconds=3600)
    assert store.refresh_manifests(all_services=True) == 1
    keyset = KeySet.from_dict(client.get("/.well-known/openflame/keys.json").json())
    assert set(keyset.keys) == {old_keyid, new_keyid}
    # A client with the new key set still accepts the cached old manifest during the overlap...
    ManifestVerifier(keyset).verify(old_doc)
    new_doc = client.get("/v1/manifests/r1").content
    assert ManifestVerifier(keyset).verify(new_doc).keyids == [new_keyid]
    # ...and not after it.
    later = datetime.now(UTC) + timedelta(hours=2)
    try:
        ManifestVerifier(keyset, clock=lambda: later).verify(old_doc)
        raise AssertionError("the rotated-out key must stop counting after the overlap")
    except ManifestRejected as e:
        assert e.reason == "untrusted_key"
    assert ManifestVerifier(keyset, clock=lambda: later).verify(new_doc).manifest.version == 2


def test_discovery_is_bounded_and_says_when_it_cut(client, store, settings, dns_server):
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cs.cmu.edu")
    key = enroll(client, h)
    names = [f"lab-{c}" for c in "edcba"]
    for i, sid in enumerate(names):
        r, _ = node_request(
            client, key, settings.apex, "register", sid, spec(sid, "cs.cmu.edu", lon=-79.9436 + i * 1e-5)
        )
        assert r.status_code == 200, r.text
    here = {"lat": 40.4433, "lon": -79.9436}
    for radius, method in ((20, "cells"), (5000, "spatial")):
        full = client.get("/v1/discover", params={**here, "radius": radius}).json()
        assert full["method"] == method and not full["truncated"]
        assert [s["service_id"] for s in full["services"]] == sorted(names)
        cut = client.get("/v1/discover", params={**here, "radius": radius, "limit": 2}).json()
        assert cut["truncated"] and [s["service_id"] for s in cut["services"]] == ["lab-a", "lab-b"]
        exact = client.get("/v1/discover", params={**here, "radius": radius, "limit": 5}).json()
        assert not exact["truncated"] and len(exact["services"]) == 5
    for bad in (0, 1001, "many"):
        r = client.get("/v1/discover", params={**here, "limit": bad})
        assert r.status_code == 422 and "limit" in r.text
