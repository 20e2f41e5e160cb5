"""Bad input: 4xx with a message that says what is wrong, never a 500, nothing written."""

from __future__ import annotations

import pytest

from openflame.testbed.onboarding import admin, enroll, make_org, node_request, prove_domain_dns, spec
from tests.protocol.helpers import star_polygon


@pytest.fixture
def org(client, store, dns_server):
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cmu.edu")
    key = enroll(client, h)
    return h, key


def put(client, h, key, body):
    return client.put(f"/v1/org/services/{body['service_id']}", json=body, headers=h, params={"node_keyid": key.keyid})


def geometry(coords):
    return {"type": "Polygon", "coordinates": coords}


@pytest.mark.parametrize(
    "geom,expect",
    [
        ({"type": "Point", "coordinates": [0, 0]}, "Polygon or MultiPolygon"),
        (geometry([[[0, 0], [0.0001, 0.0001], [0.0001, 0], [0, 0.0001], [0, 0]]]), "Self-intersection"),
        (geometry([[[0, 0], [0.0001, 0], [0.0001, 0.0001], [0, 0.0001]]]), "not closed"),
        (geometry([[[0, 0], [0.0001, 0], [0, 0]]]), "at least 4 positions"),
        (geometry([[[0, 0], [200, 0], [200, 1], [0, 1], [0, 0]]]), "longitude"),
        (geometry([[["a", 0], [1, 0], [1, 1], [0, 1], ["a", 0]]]), "numbers"),
        (geometry("nope"), "linear ring"),
    ],
)
def test_invalid_coverage(client, org, geom, expect):
    h, key = org
    body = spec("room", "cmu.edu")
    body["coverage"]["geometry"] = geom
    r = put(client, h, key, body)
    assert r.status_code == 422, r.text
    assert expect.lower() in r.json()["message"].lower()
    assert client.get("/v1/org/services/room", headers=h).status_code == 404


def test_oversized_coverage_refused_by_area_cap(client, org, settings):
    h, key = org
    body = spec("harvester", "cmu.edu")
    poly = star_polygon(40.4433, -79.9436, [900.0] * 4, 45)  # about 1.6 km2, over the 1 km2 cap
    body["coverage"]["geometry"] = {"type": "Polygon", "coordinates": [[list(p) for p in poly.exterior.coords]]}
    r = put(client, h, key, body)
    assert r.status_code == 422 and r.json()["error"] == "coverage_too_large", r.text
    assert "1,000,000" in r.json()["message"]
    r, _ = node_request(client, key, settings.apex, "register", "harvester", body)
    assert r.status_code == 422


@pytest.mark.parametrize(
    "mutate,expect",
    [
        (lambda b: b.update(service_id="Bad_ID"), "service_id"),
        (lambda b: b.update(endpoint_url="ftp://cmu.edu/"), "endpoint_url"),
        (lambda b: b.update(endpoint_url=12), "endpoint_url"),
        (lambda b: b["map"].update(metric_scale="maybe"), "metric_scale"),
        (lambda b: b["capabilities"].update(apis=["telepathy"]), "apis"),
        (lambda b: b.update(surprise=1), "surprise"),
        (lambda b: b.pop("coverage"), "coverage"),
        (lambda b: b["coverage"].update(altitude={"min_m": 5, "max_m": 1}), "min_m"),
        (lambda b: b.update(privacy={"stores_images": True, "retention_days": 0}), "retention"),
    ],
)
def test_wrong_types_and_fields(client, org, mutate, expect):
    h, _key = org
    body = spec("room", "cmu.edu")
    mutate(body)
    r = client.put("/v1/org/services/room", json=body, headers=h)
    assert r.status_code == 422, r.text
    assert expect in r.json()["message"]


def test_huge_bodies_refused(client, org, settings):
    h, _ = org
    huge = b'{"x": "' + b"a" * (settings.max_body_bytes + 10) + b'"}'
    r = client.put("/v1/org/services/room", content=huge, headers={**h, "Content-Type": "application/json"})
    assert r.status_code == 413 and r.json()["error"] == "too_large"
    r = client.post("/v1/nodes/requests", content=b"[" * 200_000, headers={"Content-Type": "application/json"})
    assert r.status_code == 413


def test_garbage_node_requests(client, org):
    for body in (b"", b"not json", b"[]", b'{"signed": {}, "signatures": []}', b'{"a": NaN}'):
        r = client.post("/v1/nodes/requests", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code in (401, 422), (body, r.status_code, r.text)
        assert r.json()["message"]


def test_bad_query_parameters(client):
    assert client.get("/v1/discover", params={"lat": 91, "lon": 0}).status_code == 422
    assert client.get("/v1/discover", params={"lat": "x", "lon": 0}).status_code == 422
    r = client.get("/v1/discover", params={"lat": 40, "lon": -79, "radius": 5000})
    assert r.status_code == 200 and r.json()["method"] == "spatial"
    assert client.get("/v1/manifests/Not_An_Id").status_code == 404


def test_bad_org_and_domain_input(client, store, org):
    adm = admin(store)
    h, _ = org
    assert (
        client.post("/v1/admin/organizations", json={"slug": "Bad Slug", "name": "x"}, headers=adm).status_code == 422
    )
    assert client.post("/v1/admin/organizations", json={"slug": "cmu", "name": "again"}, headers=adm).status_code == 409
    r = client.post("/v1/org/domains", json={"name": "not a domain"}, headers=h)
    assert r.status_code == 422 and "not a DNS domain" in r.json()["message"]
    assert client.post("/v1/org/domains", json={"name": "x.org", "method": "smtp"}, headers=h).status_code == 422
    assert client.post("/v1/org/node-keys", json={"public_hex": "zz" * 32}, headers=h).status_code == 422
    # Control characters in free text (PostgreSQL cannot store NUL at all): 422, nothing stored.
    keys_before = client.get("/v1/org/node-keys", headers=h).json()
    for body in ({"public_hex": "ab" * 32, "label": "lab\u0000"}, {"public_hex": "ab" * 32, "label": "a\nb"}):
        r = client.post("/v1/org/node-keys", json=body, headers=h)
        assert r.status_code == 422 and "label" in r.json()["message"], r.text
    assert client.get("/v1/org/node-keys", headers=h).json() == keys_before
    r = client.post("/v1/admin/organizations", json={"slug": "nul-org", "name": "N\u0000L"}, headers=adm)
    assert r.status_code == 422 and "name" in r.json()["message"]
    assert (
        client.post("/v1/admin/organizations", json={"slug": "nul-org", "name": "Née"}, headers=adm).status_code == 201
    )
