"""CORS on the node: a browser app on any origin may POST /v1/localize to a public map (the
preflight answered), none to a token map unless configured; other routes send no CORS header."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.protocol.keys import SigningKey

APP, EVIL = "https://app.example", "https://evil.example"


class StubLocalizer:
    """Enough of a localizer for the routes these tests reach (no request gets to the pipeline)."""

    calibration = None

    def confidence_method(self) -> str:
        return "inlier-logistic"


def client(**kw) -> TestClient:
    return TestClient(create_app(NodeSettings(service_id="lab", **kw), localizer=StubLocalizer()))  # type: ignore[arg-type]


def preflight(c: TestClient, origin: str):
    h = {"Origin": origin, "Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "content-type"}
    return c.options("/v1/localize", headers=h)


def test_public_map_answers_any_origin():
    with client() as c:
        p = preflight(c, APP)
        assert p.status_code == 200 and p.headers["access-control-allow-origin"] == "*"
        assert "POST" in p.headers["access-control-allow-methods"]
        r = c.post("/v1/localize", data={"request": "{}"}, headers={"Origin": APP})  # no image: refused
        assert 400 <= r.status_code < 500 and r.headers["access-control-allow-origin"] == "*"
        assert "access-control-allow-origin" not in c.get("/metrics", headers={"Origin": APP}).headers


def test_token_map_answers_no_origin_by_default_and_configured_ones():
    key = SigningKey.generate().public_key.public_hex
    access = {"mode": "token", "issuer_keys": [key]}
    with client(access=access) as c:
        p = preflight(c, APP)
        assert "access-control-allow-origin" not in p.headers and p.status_code >= 400
        r = c.post("/v1/localize", data={"request": "{}"}, headers={"Origin": APP})
        assert r.status_code == 401 and "access-control-allow-origin" not in r.headers
    with client(access=access, cors_origins=[APP + "/"]) as c:
        ok = preflight(c, APP)
        assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == APP
        assert "authorization" in ok.headers["access-control-allow-headers"].lower()
        assert preflight(c, EVIL).status_code == 400
        r = c.post("/v1/localize", data={"request": "{}"}, headers={"Origin": APP})
        assert r.status_code == 401 and r.headers["access-control-allow-origin"] == APP
        assert "www-authenticate" in r.headers["access-control-expose-headers"].lower()


def test_origins_from_the_environment_and_bad_ones():
    assert NodeSettings(cors_origins="https://a.example, https://b.example").cors_origins == [
        "https://a.example", "https://b.example",
    ]  # fmt: skip
    assert NodeSettings(cors_origins='["*"]').browser_origins() == ["*"]
    assert NodeSettings(cors_origins=[]).browser_origins() == []
    with pytest.raises(ValueError):
        NodeSettings(cors_origins=["app.example"])
