"""Refusals: every one answers 401/403 and changes nothing (both backends)."""

from __future__ import annotations

import copy

from openflame.protocol.keys import SigningKey
from openflame.protocol.registration import ServiceSpec, sign_node_request
from openflame.testbed.onboarding import admin, bearer, enroll, make_org, node_request, prove_domain_dns, spec


def setup_two_orgs(client, store, dns_server):
    adm = admin(store)
    ha, hb = make_org(client, adm, "org-a"), make_org(client, adm, "org-b")
    prove_domain_dns(client, ha, dns_server, "a.example.org")
    prove_domain_dns(client, hb, dns_server, "b.example.org")
    ka, kb = enroll(client, ha), enroll(client, hb)
    r = client.put(
        "/v1/org/services/room-a", json=spec("room-a", "a.example.org"), headers=ha, params={"node_keyid": ka.keyid}
    )
    assert r.status_code == 200, r.text
    return ha, hb, ka, kb


def snapshot(client, h):
    return client.get("/v1/org/services/room-a", headers=h).json()


def test_other_org_cannot_read_or_modify(client, store, dns_server):
    ha, hb, _, _ = setup_two_orgs(client, store, dns_server)
    before = snapshot(client, ha)
    # Another organization's service answers as a missing one (finding 17.10: 403 told it exists).
    missing = client.get("/v1/org/services/no-such-room", headers=hb)
    other = client.get("/v1/org/services/room-a", headers=hb)
    assert other.status_code == missing.status_code == 404
    assert other.json()["message"].replace("room-a", "X") == missing.json()["message"].replace("no-such-room", "X")
    moved = spec("room-a", "b.example.org")
    assert client.put("/v1/org/services/room-a", json=moved, headers=hb).status_code == 409
    assert client.delete("/v1/org/services/room-a", headers=hb).status_code == 404
    assert client.post("/v1/org/services/room-a/renew", headers=hb).status_code == 404
    assert [s["service_id"] for s in client.get("/v1/org/services", headers=hb).json()] == []
    assert snapshot(client, ha) == before


def test_revoked_and_missing_tokens(client, store, dns_server):
    ha, _, _, _ = setup_two_orgs(client, store, dns_server)
    before = snapshot(client, ha)
    r = client.post("/v1/org/tokens", json={"scopes": ["read", "write"]}, headers=ha)
    extra = bearer(r.json()["token"])
    assert client.get("/v1/org/services", headers=extra).status_code == 200
    assert client.delete(f"/v1/org/tokens/{r.json()['token_id']}", headers=ha).status_code == 204
    assert client.get("/v1/org/services", headers=extra).status_code == 401
    assert client.delete("/v1/org/services/room-a", headers=extra).status_code == 401
    assert client.get("/v1/org/services").status_code == 401
    assert client.get("/v1/org/services", headers=bearer("oft_0000000000000000_" + "x" * 43)).status_code == 401
    assert client.get("/v1/org/services", headers={"Authorization": "Basic abc"}).status_code == 401
    assert snapshot(client, ha) == before


def test_read_only_token_and_org_token_on_admin_routes(client, store, dns_server):
    ha, _, _, _ = setup_two_orgs(client, store, dns_server)
    ro = bearer(client.post("/v1/org/tokens", json={"scopes": ["read"]}, headers=ha).json()["token"])
    assert client.get("/v1/org/services", headers=ro).status_code == 200
    assert client.delete("/v1/org/services/room-a", headers=ro).status_code == 403
    assert client.post("/v1/admin/organizations", json={"slug": "x", "name": "x"}, headers=ha).status_code == 403
    assert client.get("/v1/org/services/room-a", headers=ha).json()["live"]


def test_node_key_of_another_org_refused(client, store, settings, dns_server):
    ha, _, _, kb = setup_two_orgs(client, store, dns_server)
    before = snapshot(client, ha)
    body = spec("room-a", "a.example.org")
    r, _ = node_request(client, kb, settings.apex, "register", "room-a", body)
    assert r.status_code == 409 and r.json()["error"] == "unavailable"  # taken, and no more is said
    r, _ = node_request(client, kb, settings.apex, "deregister", "room-a")
    assert r.status_code == 404 and r.json()["error"] == "not_found"  # as if it did not exist
    # Binding org B's key through org A's API is refused too.
    r = client.put("/v1/org/services/room-a", json=body, headers=ha, params={"node_keyid": kb.keyid})
    assert r.status_code == 403 and r.json()["error"] == "bad_node_key"
    assert snapshot(client, ha) == before


def test_unenrolled_and_revoked_node_keys(client, store, settings, dns_server):
    ha, _, ka, _ = setup_two_orgs(client, store, dns_server)
    before = snapshot(client, ha)
    r, _ = node_request(client, SigningKey.generate(), settings.apex, "deregister", "room-a")
    assert r.status_code == 401 and r.json()["error"] == "unknown_key"
    assert client.delete(f"/v1/org/node-keys/{ka.keyid}", headers=ha).status_code == 204
    r, _ = node_request(client, ka, settings.apex, "renew", "room-a")
    assert r.status_code == 401
    after = snapshot(client, ha)
    assert after["version"] == before["version"] and after["lease_expires_at"] == before["lease_expires_at"]


def test_replayed_signed_request_refused(client, store, settings, dns_server):
    ha, _, ka, _ = setup_two_orgs(client, store, dns_server)
    r, doc = node_request(client, ka, settings.apex, "renew", "room-a")
    assert r.status_code == 200
    lease = snapshot(client, ha)["lease_expires_at"]
    r, _ = node_request(client, ka, settings.apex, "renew", "room-a", document=doc)
    assert r.status_code == 401 and r.json()["error"] == "replay"
    assert snapshot(client, ha)["lease_expires_at"] == lease


def test_stale_tampered_and_misaddressed_requests(client, store, settings, dns_server):
    from datetime import UTC, datetime, timedelta

    ha, _, ka, _ = setup_two_orgs(client, store, dns_server)
    before = snapshot(client, ha)
    old = sign_node_request(ka, "deregister", settings.apex, "room-a", now=datetime.now(UTC) - timedelta(hours=1))
    r, _ = node_request(client, ka, settings.apex, "deregister", "room-a", document=old)
    assert r.status_code == 401 and r.json()["error"] == "stale"
    doc = sign_node_request(ka, "renew", settings.apex, "room-a")
    tampered = doc.replace(b'"renew"', b'"deregister"')
    r, _ = node_request(client, ka, settings.apex, "deregister", "room-a", document=tampered)
    assert r.status_code == 401 and r.json()["error"] == "bad_signature"
    other = sign_node_request(ka, "deregister", "vps.other.example", "room-a")
    r, _ = node_request(client, ka, settings.apex, "deregister", "room-a", document=other)
    assert r.status_code == 422 and r.json()["error"] == "wrong_registry"
    assert snapshot(client, ha) == before


def test_endpoint_outside_verified_domains_refused(client, store, settings, dns_server):
    ha, _, ka, _ = setup_two_orgs(client, store, dns_server)
    for url in ("https://vps.b.example.org/", "https://evil-a.example.org/", "https://a.example.org.evil.com/"):
        body = spec("room-x", "a.example.org", endpoint_url=url)
        r = client.put("/v1/org/services/room-x", json=body, headers=ha, params={"node_keyid": ka.keyid})
        assert r.status_code == 403 and r.json()["error"] == "domain_not_verified", (url, r.text)
        r, _ = node_request(client, ka, settings.apex, "register", "room-x", body)
        assert r.status_code == 403
    assert client.get("/v1/org/services/room-x", headers=ha).status_code == 404
    # A pending (unverified) domain does not count either.
    client.post("/v1/org/domains", json={"name": "pending.example.org"}, headers=ha)
    body = spec("room-y", "pending.example.org")
    assert (
        client.put("/v1/org/services/room-y", json=body, headers=ha, params={"node_keyid": ka.keyid}).status_code == 403
    )


def test_domain_verified_by_another_org_refused(client, store, dns_server):
    _ha, hb, _, _ = setup_two_orgs(client, store, dns_server)
    r = client.post("/v1/org/domains", json={"name": "a.example.org"}, headers=hb)
    ch = r.json()["challenge"]
    dns_server.records[ch["name"]] = [*dns_server.records.get(ch["name"], []), ch["value"]]
    r = client.post("/v1/org/domains/a.example.org/verify", headers=hb)
    assert r.status_code == 409 and r.json()["error"] == "domain_taken"


def test_signed_register_body_mismatch(client, store, settings, dns_server):
    _ha, _, ka, _ = setup_two_orgs(client, store, dns_server)
    body = copy.deepcopy(spec("room-z", "a.example.org"))
    doc = sign_node_request(ka, "register", settings.apex, "other-id", ServiceSpec.model_validate(body))
    r, _ = node_request(client, ka, settings.apex, "register", "other-id", document=doc)
    assert r.status_code == 422 and "differs" in r.json()["message"]
