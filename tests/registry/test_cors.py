"""CORS on the registry: browsers on any origin read manifests, HTTP discovery and /.well-known
(the data a web client needs); no origin reaches the write API unless the operator allows it."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore

APP, EVIL, CONSOLE = "https://app.example", "https://evil.example", "https://console.example"


def make_client(tmp_path: Path, **cors) -> TestClient:
    s = RegistrySettings(data_dir=tmp_path / "r", apex="vps.test.openflame.example", publisher="none", **cors)
    st = RegistryStore(s)
    migrate(st.engine)
    return TestClient(create_app(s, st), raise_server_exceptions=False)


def preflight(c: TestClient, path: str, origin: str, method: str = "GET", headers: str = ""):
    h = {"Origin": origin, "Access-Control-Request-Method": method}
    if headers:
        h["Access-Control-Request-Headers"] = headers
    return c.options(path, headers=h)


def test_public_reads_answer_any_origin_and_writes_none_by_default(tmp_path):
    with make_client(tmp_path) as c:
        for path in ("/v1/discover?lat=40.44&lon=-79.94&radius=30", "/.well-known/openflame/keys.json",
                     "/v1/manifests/nobody"):  # fmt: skip
            r = c.get(path, headers={"Origin": APP})
            assert r.headers.get("access-control-allow-origin") == "*", path
            p = preflight(c, path.split("?")[0], APP, headers="if-none-match")
            assert p.status_code == 200 and p.headers["access-control-allow-origin"] == "*", path
            assert "GET" in p.headers["access-control-allow-methods"]
        assert "etag" in c.get("/v1/manifests/x", headers={"Origin": APP}).headers["access-control-expose-headers"]
        # a public route is still read-only for browsers
        assert preflight(c, "/v1/discover", APP, "POST").status_code == 400
        # the write API: no CORS header on the answer, the preflight refused
        r = c.post("/v1/admin/organizations", json={"slug": "x", "name": "X"}, headers={"Origin": APP})
        assert r.status_code == 401 and "access-control-allow-origin" not in r.headers
        p = preflight(c, "/v1/org/domains", APP, "POST", "authorization,content-type")
        assert p.status_code == 403 and "access-control-allow-origin" not in p.headers
        assert p.json()["error"] == "forbidden"
        # no Origin header: not a browser cross-origin request, answered as before
        assert "access-control-allow-origin" not in c.get("/v1/discover?lat=0&lon=0").headers
        assert c.options("/v1/org/domains").status_code == 405


def test_configured_origins(tmp_path):
    with make_client(tmp_path, cors_public_origins=[APP], cors_write_origins=[CONSOLE + "/"]) as c:
        assert c.get("/v1/discover?lat=0&lon=0", headers={"Origin": APP}).headers["access-control-allow-origin"] == APP
        r = c.get("/v1/discover?lat=0&lon=0", headers={"Origin": EVIL})
        assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
        p = preflight(c, "/v1/manifests/x", EVIL)
        assert p.status_code == 400 and "access-control-allow-origin" not in p.headers
        ok = preflight(c, "/v1/org/domains", CONSOLE, "POST", "authorization,content-type")
        assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == CONSOLE
        assert "authorization" in ok.headers["access-control-allow-headers"].lower()
        assert preflight(c, "/v1/org/domains", APP, "POST", "authorization").status_code == 400
        w = c.post("/v1/admin/organizations", json={"slug": "x", "name": "X"}, headers={"Origin": CONSOLE})
        assert w.status_code == 401 and w.headers["access-control-allow-origin"] == CONSOLE


def test_no_public_origins_and_bad_origins(tmp_path):
    with make_client(tmp_path, cors_public_origins=[]) as c:
        assert "access-control-allow-origin" not in c.get("/v1/discover?lat=0&lon=0", headers={"Origin": APP}).headers
        assert preflight(c, "/v1/discover", APP).status_code == 403
    for bad in (["app.example"], ["https://app.example/path"]):
        with pytest.raises(ValidationError):
            RegistrySettings(data_dir=tmp_path, cors_public_origins=bad)
