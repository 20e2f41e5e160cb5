"""The waypoints API (docs/protocol.md §18) without a browser: reads for whoever may use the map,
writes only with a token from the configured issuer holding the write scope, every refusal an
ErrorOut, bounded bodies, revisions with If-Match, atomic writes that survive a restart, and a
waypoints file that does not parse or belongs to another map stops the node instead of being
overwritten. (The node page's own test is tests/web/test_pages.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.node.waypoints import FORMAT
from openflame.testbed.federation import ANCHOR

from .helpers import ISSUER, KEY, OTHER, WP, StubLocalizer, bearer, make


def test_write_read_move_delete_and_restart(tmp_path: Path):
    with make(tmp_path) as c:
        doc = c.get("/v1/waypoints")
        assert doc.status_code == 200 and doc.headers["etag"] == '"r0"'
        assert doc.json() == {"format": FORMAT, "service_id": "lab", "frame_id": "lab-scan", "revision": 0,
                              "updated": None, "waypoints": []}  # fmt: skip
        r = c.post("/v1/waypoints", json=WP, headers={**bearer(), "If-Match": '"r0"'})
        assert r.status_code == 201, r.text
        wid = r.json()["waypoint"]["id"]
        assert r.json()["revision"] == 1 and r.headers["etag"] == '"r1"'
        assert c.get("/v1/waypoints", headers={"If-None-Match": '"r1"'}).status_code == 304
        # A stale revision is refused and changes nothing.
        moved = {**WP, "position": {"x": 2.0, "y": 1.0, "z": 0.5}}
        stale = c.put(f"/v1/waypoints/{wid}", json=moved, headers={**bearer(), "If-Match": '"r0"'})
        assert stale.status_code == 412 and stale.json()["error"] == "precondition_failed"
        ok = c.put(f"/v1/waypoints/{wid}", json=moved, headers={**bearer(), "If-Match": '"r1"'})
        assert ok.status_code == 200 and ok.json()["waypoint"]["position"]["x"] == 2.0
        c.post("/v1/waypoints", json={**WP, "name": "Door"}, headers=bearer()).raise_for_status()
        gj = c.get("/v1/waypoints.geojson")
        assert gj.headers["content-type"].startswith("application/geo+json")
        feats = gj.json()["features"]
        assert [f["properties"]["name"] for f in feats] == ["Fire exit", "Door"]
        lon, lat, _ = feats[0]["geometry"]["coordinates"]
        assert abs(lat - ANCHOR.position.lat) < 1e-3 and abs(lon - ANCHOR.position.lon) < 1e-3
        assert c.delete("/v1/waypoints/wp-nope", headers=bearer()).status_code == 404
        assert c.delete(f"/v1/waypoints/{wid}", headers=bearer()).json()["revision"] == 4
    # The file beside the map holds exactly the document; a new node (a restart) serves it again.
    stored = json.loads((tmp_path / "map.waypoints.json").read_text())
    assert stored["revision"] == 4 and [w["name"] for w in stored["waypoints"]] == ["Door"]
    with make(tmp_path) as c:
        assert [w["name"] for w in c.get("/v1/waypoints").json()["waypoints"]] == ["Door"]
    assert not list(tmp_path.glob("*.tmp*"))  # no temporary file left behind


@pytest.mark.parametrize(
    ("headers", "status", "code"),
    [
        ({}, 401, "unauthorized"),
        ({"Authorization": "Bearer not-a-jwt"}, 401, "unauthorized"),
        (None, 403, "insufficient_scope"),  # a valid token without the write scope
        ("other-key", 401, "unauthorized"),
        ("other-aud", 401, "unauthorized"),
    ],
)
def test_writes_need_the_write_scope_from_the_issuer(tmp_path: Path, headers, status, code):
    h = {
        None: bearer(scope="localize"), "other-key": bearer(key=OTHER), "other-aud": bearer(aud="kitchen"),
    }.get(headers, headers) if not isinstance(headers, dict) else headers  # fmt: skip
    with make(tmp_path) as c:
        r = c.post("/v1/waypoints", json=WP, headers=h)
        assert r.status_code == status and r.json()["error"] == code, r.text
        assert "www-authenticate" in r.headers
        assert c.get("/v1/waypoints").json()["revision"] == 0


def test_bad_bodies_are_refused_and_change_nothing(tmp_path: Path):
    with make(tmp_path, waypoints={"max_body_bytes": 1024, "max_waypoints": 1}) as c:
        big = {**WP, "description": "x" * 2000}
        assert c.post("/v1/waypoints", content=json.dumps(big), headers={**bearer(), "Content-Type":
                      "application/json"}).status_code == 413  # fmt: skip
        for bad in (
            {**WP, "name": "  "},
            {**WP, "tags": ["bad\ttag"]},
            {**WP, "position": {"x": 1e9, "y": 0, "z": 0}},  # far outside the map
            {**WP, "position": {"x": "nan", "y": 0, "z": 0}},
            {**WP, "extra": 1},
        ):
            r = c.post("/v1/waypoints", json=bad, headers=bearer())
            assert r.status_code == 422 and r.json()["error"] in ("invalid", "validation_error"), (bad, r.text)
        assert c.post("/v1/waypoints", json=WP, headers=bearer()).status_code == 201
        full = c.post("/v1/waypoints", json=WP, headers=bearer())
        assert full.status_code == 409 and full.json()["error"] == "too_many"
        assert c.get("/v1/waypoints").json()["revision"] == 1


def test_no_issuer_no_writes_and_token_maps_guard_reads(tmp_path: Path):
    with make(tmp_path, access={}) as c:
        r = c.post("/v1/waypoints", json=WP, headers=bearer())
        assert r.status_code == 403 and "accepts no waypoint writes" in r.json()["message"]
    tok = {"mode": "token", "issuer_keys": [KEY.public_key.public_hex], "issuer": ISSUER}
    with make(tmp_path, access=tok) as c:
        assert c.get("/v1/waypoints").status_code == 401
        assert c.get("/v1/waypoints", headers=bearer(scope=None)).status_code == 200


def test_a_bad_waypoints_file_stops_the_node(tmp_path: Path):
    f = tmp_path / "map.waypoints.json"
    f.write_text("{not json")
    with pytest.raises(ValueError, match="cannot be read"):
        make(tmp_path)
    f.write_text(json.dumps({"format": FORMAT, "frame_id": "kitchen-scan", "revision": 0, "waypoints": []}))
    with pytest.raises(ValueError, match="is for map frame 'kitchen-scan'"):
        make(tmp_path)
    assert "kitchen-scan" in f.read_text()  # left as it was


def test_the_node_page_is_served_from_the_build_or_refused_in_words(tmp_path: Path):
    missing = NodeSettings(service_id="lab", web={"assets_dir": str(tmp_path / "none")})
    with TestClient(create_app(missing, localizer=StubLocalizer(tmp_path / "map"))) as c:  # type: ignore[arg-type]
        r = c.get("/")
        assert r.status_code == 503 and "npm run build" in r.json()["message"]
    (tmp_path / "web" / "node").mkdir(parents=True)
    (tmp_path / "web" / "node" / "index.html").write_text("<!doctype html><title>node</title>")
    ok = NodeSettings(service_id="lab", web={"assets_dir": str(tmp_path / "web"), "tile_url":
                      "https://tiles.example/{z}/{x}/{y}.png"})  # fmt: skip
    with TestClient(create_app(ok, localizer=StubLocalizer(tmp_path / "map"))) as c:  # type: ignore[arg-type]
        r = c.get("/")
        assert (
            r.status_code == 200
            and "img-src 'self' data: blob: https://tiles.example" in (r.headers["content-security-policy"])
        )
        assert c.get("/web/..%2F..%2Fetc%2Fpasswd").status_code == 404
