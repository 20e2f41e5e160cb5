"""Regressions found by the OpenAPI fuzz test (tests/e2e/test_openapi_fuzz.py): each answer is one the
registry's OpenAPI documents, in the documented shape."""

from __future__ import annotations

import jsonschema
import pytest

from openflame.testbed.onboarding import admin, enroll, make_org, node_request, prove_domain_dns, spec


def documented(client, path: str, method: str, status: int) -> dict:
    """The OpenAPI response object the registry declares for ``status`` (fails if none)."""
    responses = client.get("/openapi.json").json()["paths"][path][method]["responses"]
    assert str(status) in responses, f"{method.upper()} {path}: {status} not among {sorted(responses)}"
    return responses[str(status)]


def error_schema(client) -> dict:
    """The documented error body, with the document's components so its references resolve."""
    doc = client.get("/openapi.json").json()
    return {"$ref": "#/components/schemas/ErrorOut", "components": doc["components"]}


@pytest.mark.parametrize(
    "method,path,body",
    [
        # Found by the fuzzer: a body that is not JSON got FastAPI's {"detail": "There was an error parsing the body"}.
        ("post", "/v1/admin/organizations", b"\xf1=\x0cri\xe7@g\xb6\xbd"),
        ("post", "/v1/org/node-keys", b'{"public_hex": '),
        ("put", "/v1/org/services/room", b"\xff\xfe{"),
    ],
)
def test_unparsable_json_body_is_a_documented_error(client, store, method, path, body):
    h = make_org(client, admin(store), "cmu")
    headers = {**(admin(store) if "/admin/" in path else h), "Content-Type": "application/json"}
    r = client.request(method.upper(), path, content=body, headers=headers)
    # Bytes that are not UTF-8 fail in Starlette (400); text that is not JSON fails in FastAPI (422).
    try:
        body.decode()
        expected = 422
    except UnicodeDecodeError:
        expected = 400
    assert r.status_code == expected, r.text
    documented(client, path.replace("/room", "/{service_id}"), method, r.status_code)
    jsonschema.validate(r.json(), error_schema(client))
    assert r.json()["error"] in ("bad_request", "invalid") and r.json()["message"]


def test_unknown_route_and_method_answer_in_the_error_shape(client):
    r = client.get("/v1/no-such-thing")
    assert r.status_code == 404 and r.json()["error"] == "not_found", r.text
    jsonschema.validate(r.json(), error_schema(client))
    r = client.patch("/v1/discover")
    assert r.status_code == 405 and r.json()["error"] == "method_not_allowed", r.text
    assert "GET" in r.headers["allow"]


def test_manifest_not_modified_is_documented(client, store, dns_server):
    # Found by the fuzzer: If-None-Match with the current ETag gave 304, which the OpenAPI did not list.
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cmu.edu")
    key = enroll(client, h)
    r = client.put("/v1/org/services/room", json=spec("room", "cmu.edu"), headers=h, params={"node_keyid": key.keyid})
    assert r.status_code == 200, r.text
    r = client.get("/v1/manifests/room")
    assert r.status_code == 200
    etag = r.headers["ETag"]
    r = client.get("/v1/manifests/room", headers={"If-None-Match": f'"other", {etag}'})
    assert r.status_code == 304 and r.headers["ETag"] == etag and not r.content
    declared = documented(client, "/v1/manifests/{service_id}", "get", 304)
    assert {"ETag", "Cache-Control"} <= set(declared["headers"])
    assert {"ETag", "Cache-Control"} <= set(documented(client, "/v1/manifests/{service_id}", "get", 200)["headers"])


@pytest.mark.parametrize("url", ["https://vps.cmu.edu:99999/", "https://vps.cmu.edu:abc/", "http://vps.cmu.edu:-1/"])
def test_endpoint_with_a_bad_port_is_refused_not_a_500(client, store, dns_server, settings, url):
    # Found by the fuzz test's endpoint steering: urllib raised ValueError from ServiceSpec.port, a 500.
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cmu.edu")
    key = enroll(client, h)
    body = spec("room", "cmu.edu", endpoint_url=url)
    r = client.put("/v1/org/services/room", json=body, headers=h, params={"node_keyid": key.keyid})
    # The protocol's ServiceSpec now refuses such URLs itself, so the request fails validation.
    assert r.status_code == 422 and r.json()["error"] == "invalid" and "port" in r.json()["message"].lower()
    # The same spec in a signed node request (signed by hand: the SDK would refuse to build it).
    import secrets
    from datetime import UTC, datetime

    from openflame.protocol.canonical import canonical_bytes
    from openflame.protocol.timefmt import format_time

    signed = {
        "_type": "openflame/node-request",
        "action": "register",
        "registry": settings.apex,
        "service_id": "room",
        "timestamp": format_time(datetime.now(UTC)),
        "nonce": secrets.token_urlsafe(18),
        "service": body,
    }
    doc = canonical_bytes(
        {"signed": signed, "signatures": [{"keyid": key.keyid, "sig": key.sign(canonical_bytes(signed)).hex()}]}
    )
    r, _ = node_request(client, key, settings.apex, "register", "room", document=doc)
    assert r.status_code == 422 and r.json()["error"] == "invalid" and "port" in r.json()["message"].lower(), r.text
    assert client.get("/v1/org/services/room", headers=h).status_code == 404


def test_every_operation_declares_the_rate_limit_answer(client):
    """A rate limit sits in front of every route, so every operation documents 429 (ErrorOut with
    Retry-After): a client generated from the document expects it anywhere."""
    doc = client.get("/openapi.json").json()
    ops = [(path, m, op) for path, item in doc["paths"].items() for m, op in item.items() if isinstance(op, dict)]
    assert len(ops) >= 20
    for path, method, op in ops:
        answer = op["responses"].get("429")
        assert answer is not None, f"{method.upper()} {path} does not declare 429"
        assert answer["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorOut"}
        assert "Retry-After" in answer["headers"]
