"""The node page's bodies from a real node on a real map (docs/protocol.md §19): ``GET /v1/node``
and ``GET /v1/map`` are openflame.protocol.nodeinfo's models, written back unchanged by them, with
the values of the bundle they describe, and the OpenAPI document names them. (The shared vectors:
tests/protocol/test_page_body_vectors.py; the page in Chromium: tests/web/test_pages.py.)"""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.localizer import Localizer
from openflame.node.server import create_app
from openflame.protocol.nodeinfo import POINTS_LAYOUT, MapInfo, NodeInfo


def _schema_name(doc: dict, path: str) -> str:
    ok = doc["paths"][path]["get"]["responses"]["200"]
    return ok["content"]["application/json"]["schema"]["$ref"].rsplit("/")[-1]


def test_node_and_map_answers_are_their_models(demo_maps, building, tmp_path: Path):
    path = demo_maps[building.rooms[0].name]
    s = NodeSettings(service_id="lab", map=path, web={"enabled": True, "tile_url": "https://t.example/{z}/{x}/{y}.png",
                     "max_points": 1000}, waypoints={"file": tmp_path / "waypoints.json"})  # fmt: skip
    bundle = MapBundle(path)
    with TestClient(create_app(s, localizer=Localizer(bundle, s))) as c:
        node, mapinfo = c.get("/v1/node"), c.get("/v1/map")
        assert node.status_code == 200 and mapinfo.status_code == 200
        node, mapinfo = node.json(), mapinfo.json()
        # Same keys and values as the models write them: nothing added, dropped or converted.
        assert NodeInfo.model_validate(node).model_dump(mode="json") == node
        assert MapInfo.model_validate(mapinfo).model_dump(mode="json") == mapinfo
        points = c.get("/v1/map/points")
        doc = c.get("/openapi.json").json()
    meta = bundle.meta
    assert node["service_id"] == "lab" and node["name"] == "lab" and node["registration"] is None
    assert node["map"]["frame_id"] == meta.frame_id == mapinfo["frame_id"]
    assert node["map"]["images"] == meta.num_images == len(mapinfo["cameras"]) == len(bundle.images)
    assert node["map"]["points3D"] == meta.num_points3D
    assert node["tiles"] == {"url": "https://t.example/{z}/{x}/{y}.png", "attribution": ""}
    assert node["waypoints"] == {"count": 0, "revision": 0, "max": s.waypoints.max_waypoints,
                                 "geojson": meta.geo_anchor is not None and meta.metric_scale}  # fmt: skip
    assert {k: v for k, v in mapinfo.items() if k in node["map"]} == node["map"]
    n = min(1000, len(bundle.xyz))
    assert mapinfo["points"] == {"url": "/v1/map/points", "count": n, "total": len(bundle.xyz), "layout": POINTS_LAYOUT}
    assert int(points.headers["X-OpenFLAME-Points"]) == n and len(points.content) == n * 15
    assert [cam["name"] for cam in mapinfo["cameras"]] == [m.name for m in bundle.images]
    assert all(lo <= hi for lo, hi in zip(mapinfo["bounds"]["min"], mapinfo["bounds"]["max"], strict=True))
    assert _schema_name(doc, "/v1/node") == "NodeInfo" and _schema_name(doc, "/v1/map") == "MapInfo"
