"""The node's one token check (vps-node/src/openflame/node/tokens.py): every write route of a
node, found on the app itself (a new one is checked without a change here), answers a missing
or a bad token with the same 401 ErrorOut and the same ``WWW-Authenticate``, which is the form
``/v1/localize`` answers with (its body is the protocol's LocalizationResponse, §16)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.protocol.access import issue_token
from openflame.protocol.keys import SigningKey

from .helpers import ISSUER, KEY, StubLocalizer

OTHER = SigningKey.generate()
WRITES = {"POST", "PUT", "PATCH", "DELETE"}

#: (case, Authorization header or None, the header the node must answer with, the reason)
CASES = [
    ("missing", None, 'Bearer error="invalid_request", error_description="missing"', "missing"),
    ("malformed", "Bearer not-a-jwt", 'Bearer error="invalid_token", error_description="malformed"', "malformed"),
    ("other-issuer-key", "other", 'Bearer error="invalid_token", error_description="unknown_key"', "unknown_key"),
]


def _client(tmp_path: Path, mode: str = "public") -> TestClient:
    s = NodeSettings(
        service_id="lab", web={"enabled": True, "assets_dir": str(tmp_path / "no-assets")},
        access={"mode": mode, "issuer_keys": [KEY.public_key.public_hex], "issuer": ISSUER},
        scan={"dir": str(tmp_path / "scans"), "conf": "sift"},
    )  # fmt: skip
    return TestClient(create_app(s, localizer=StubLocalizer(tmp_path / "map")))  # type: ignore[arg-type]


def _headers(auth: str | None) -> dict[str, str]:
    if auth is None:
        return {}
    if auth == "other":
        return {"Authorization": f"Bearer {issue_token(OTHER, 'lab', issuer=ISSUER, scope='waypoints:write')}"}
    return {"Authorization": auth}


def _write_routes(c: TestClient) -> list[tuple[str, str]]:
    out = []
    for r in c.app.routes:
        methods = getattr(r, "methods", None) or set()
        path = getattr(r, "path", "")
        if path == "/v1/localize":
            continue  # not a write: its own body kind, checked below
        params = getattr(getattr(r, "dependant", None), "path_params", [])
        ints = {f.name for f in params if f.field_info.annotation is int}
        filled = re.sub(r"\{([^}]+)\}", lambda m, ints=ints: "0" if m.group(1) in ints else "x0123456789abcdef", path)
        out.extend((m, filled) for m in sorted(methods & WRITES))
    return out


@pytest.mark.parametrize(("case", "auth", "challenge", "reason"), CASES, ids=[c[0] for c in CASES])
def test_every_write_route_refuses_a_bad_token_alike(tmp_path: Path, case, auth, challenge, reason):
    with _client(tmp_path) as c:
        routes = _write_routes(c)
        paths = {p for _, p in routes}
        # The enumeration finds the routes known today (it is not empty by accident).
        assert {"/v1/waypoints", "/v1/waypoints/x0123456789abcdef", "/v1/map/georegistration", "/v1/scans"} <= paths
        bodies = {}
        for method, path in routes:
            r = c.request(method, path, headers=_headers(auth))
            assert r.status_code == 401, (method, path, r.status_code, r.text)
            assert r.headers["www-authenticate"] == challenge, (method, path, r.headers)
            body = r.json()
            assert body["error"] == "unauthorized" and body["message"].startswith(reason + ": "), (method, path, body)
            bodies[(method, path)] = body
        assert len({repr(sorted(b.items())) for b in bodies.values()}) == 1, bodies


@pytest.mark.parametrize(("case", "auth", "challenge", "reason"), CASES, ids=[c[0] for c in CASES])
def test_localize_and_reads_answer_the_same_challenge(tmp_path: Path, case, auth, challenge, reason):
    with _client(tmp_path, mode="token") as c:
        write = c.post("/v1/waypoints", headers=_headers(auth))
        read = c.get("/v1/waypoints", headers=_headers(auth))
        loc = c.post("/v1/localize", headers=_headers(auth))
        for r in (write, read, loc):
            assert r.status_code == 401 and r.headers["www-authenticate"] == challenge, (r.url, r.headers, r.text)
        assert read.json() == write.json()
        assert loc.json()["status"] == "unauthorized" and loc.json()["message"] == write.json()["message"]
