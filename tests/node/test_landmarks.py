"""Landmarks on a node (docs/protocol.md §18.4): a waypoint written with a kind is served with it
(document and GeoJSON), a plain waypoint is served without one (what 1.1 readers accept), an
unknown kind is refused, and the Python SDK fetches the document from the node and places a
landmark in the app's frame through the selected service."""

from __future__ import annotations

import asyncio
from pathlib import Path
from types import SimpleNamespace

import httpx
import numpy as np
import pytest

from openflame.client.landmarks import fetch_waypoints, resolve_landmark
from openflame.protocol.geometry import Sim3
from openflame.protocol.pose import quat_to_matrix
from openflame.protocol.waypoints import LandmarkError

from .helpers import WP, bearer, make


def test_landmarks_are_written_served_and_placed_in_the_app_frame(tmp_path: Path):
    with make(tmp_path) as c:
        door = c.post("/v1/waypoints", json={**WP, "name": "Main door", "kind": "door"}, headers=bearer())
        assert door.status_code == 201, door.text
        plain = c.post("/v1/waypoints", json=WP, headers=bearer()).json()["waypoint"]
        assert "kind" not in plain
        bad = c.post("/v1/waypoints", json={**WP, "kind": "window"}, headers=bearer())
        assert bad.status_code == 422 and "kind" in bad.json()["message"]
        doc = c.get("/v1/waypoints").json()
        kinds = {w["name"]: w.get("kind", "-") for w in doc["waypoints"]}
        assert kinds == {"Main door": "door", "Fire exit": "-"}
        feats = c.get("/v1/waypoints.geojson").json()["features"]
        assert [f["properties"]["kind"] for f in feats] == ["door", None]
        app = c.app
    did = door.json()["waypoint"]["id"]

    async def fetch():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://node") as client:
            return await fetch_waypoints(client, "http://node/")

    got = asyncio.run(fetch())
    assert got.frame_id == "lab-scan" and [w.kind for w in got.waypoints] == ["door", None]
    q = np.array([0.1, -0.3, 0.5, 0.8])
    T = Sim3(quat_to_matrix(q / np.linalg.norm(q)), np.array([4.0, -1.0, 0.5]), 1.0)
    manifest = SimpleNamespace(map=SimpleNamespace(frame_id="lab-scan"))
    session = SimpleNamespace(selected="lab", services={"lab": SimpleNamespace(manifest=manifest)},
                              graph=SimpleNamespace(app_from_map=lambda sid: T if sid == "lab" else None))  # fmt: skip
    p = resolve_landmark(session, got, did)
    assert np.allclose(p, T.R @ np.array([1.0, 2.0, 0.5]) + T.t)
    assert resolve_landmark(SimpleNamespace(**{**vars(session), "selected": None}), got, did) is None
    other = SimpleNamespace(map=SimpleNamespace(frame_id="another-map"))
    with pytest.raises(LandmarkError, match="frame"):
        resolve_landmark(SimpleNamespace(**{**vars(session), "services": {"lab": SimpleNamespace(manifest=other)}}),
                         got, did)  # fmt: skip
    with pytest.raises(LandmarkError, match="no landmark"):
        resolve_landmark(session, got, "nope")


def test_the_store_takes_a_newer_file_at_a_swap_and_ignores_others(tmp_path: Path):
    import json

    from openflame.node.waypoints import WaypointIn, WaypointStore

    path = tmp_path / "map.waypoints.json"
    store = WaypointStore(path, "lab-scan", "lab")
    store.create(WaypointIn.model_validate({"name": "Door", "kind": "door", "position": {"x": 0, "y": 0, "z": 0}}))
    doc = json.loads(path.read_text())
    lift = {**doc["waypoints"][0], "id": "lift-1", "kind": "elevator"}
    merged = {**doc, "revision": doc["revision"] + 1, "waypoints": [*doc["waypoints"], lift]}
    path.write_text(json.dumps(merged))
    assert store.reload() and [w.id for w in store.document().waypoints][-1] == "lift-1"
    path.write_text(json.dumps({**merged, "revision": 1}))  # older: ignored
    assert not store.reload() and store.document().revision == 2
    path.write_text(json.dumps({**merged, "revision": 9, "frame_id": "other"}))  # another frame: ignored
    assert not store.reload() and store.document().frame_id == "lab-scan"
    path.write_text("{not json")
    assert not store.reload()
