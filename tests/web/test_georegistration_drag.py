"""Geo-registration on the node page by hand and from two control points, in Debian's
Chromium: the lab's map, its geo anchor taken away and its up axis declared (a gravity-aligned
map: the building's frame is East-North-Up), is served by a node of the demo federation.

- By hand: the organization presses "Place by hand", drags the map's footprint (its points seen
  from above) with the mouse so that the map's centre lies on its true latitude and longitude, then
  drags the footprint's turn handle (a map point the page names) onto that point's true place; for
  a copy of the map without metric scale (scaled by 0.4, declared non-metric) the same drag also
  stretches it. Saved with a stated accuracy, the anchor must put every camera within
  ``TOLERANCE_M`` of where it is on the Earth; the map version, the manifest and the registry
  explorer's copy of the manifest follow.
- Two control points: picked on the page as tests/web/test_georegistration_page.py picks four; the
  node's fit (a dry run) is shown before saving, nothing saved by it; then saved.

The true placement is the building's: every map point has a true latitude, longitude and height
under the map's original anchor (taken from the cached map, which is copied, never written)."""

from __future__ import annotations

import json
import shutil
import time

import httpx
import numpy as np
import pycolmap
import pytest

from openflame.protocol.pose import GeoPose, RigidPose, geodetic_to_ecef, map_pose_to_geopose, quat_to_matrix
from openflame.testbed.browser import Browser
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation
from tests.web.conftest import ISSUER, ISSUER_KEY, SHOTS, write_token
from tests.web.helpers import assert_clean
from tests.web.nodepage import NEAREST_MAP_POINT_JS

#: A drag ends on a whole pixel (about 3 cm at the page's zoom) and the handle is about 4 m from the
#: centre: a pixel there turns the map by about 0.5 degree, 4 cm at the far end of the lab.
TOLERANCE_M = 0.25
SCALE = 0.4  # the copy without metric scale: its coordinates are the metric map's times this


def _map_copy(src, dst, metric: bool) -> tuple[GeoPose, float]:
    """The cached map copied without its anchor and with its up axis; scaled by SCALE when not
    metric. Returns (the true anchor of the metric map, map units per metre of this copy)."""
    shutil.copytree(src, dst, symlinks=True)
    meta = json.loads((dst / "metadata.json").read_text())
    truth = GeoPose.model_validate(meta["geo_anchor"])
    q = truth.quaternion
    up = quat_to_matrix(np.array([q.x, q.y, q.z, q.w])).T @ np.array([0.0, 0.0, 1.0])  # ENU up in map axes
    meta["geo_anchor"] = None
    meta["up"] = dict(zip("xyz", map(float, up), strict=True))
    k = 1.0
    if not metric:
        k = SCALE
        rec = pycolmap.Reconstruction(str(dst / "reconstruction"))
        rec.transform(pycolmap.Sim3d(k, pycolmap.Rotation3d(np.eye(3)), np.zeros(3)))
        shutil.rmtree(dst / "reconstruction")
        (dst / "reconstruction").mkdir()
        rec.write_binary(str(dst / "reconstruction"))
        meta["metric_scale"] = False
    (dst / "metadata.json").unlink()  # the copy's own file (never the cache's, were it a link)
    (dst / "metadata.json").write_text(json.dumps(meta))
    return truth, k


@pytest.fixture(params=[True, False], ids=["metric", "without-scale"])
def geo_node(request, tmp_path, building, demo_maps, web_build):
    room = building.rooms[0]
    truth, k = _map_copy(demo_maps[room.name], tmp_path / "lab-map", metric=request.param)
    f = LocalFederation(tmp_path / "fed", DEMO_NODE_ENV, doh=False).start()
    try:
        settings = {
            "access": {"issuer_keys": [ISSUER_KEY.public_key.public_hex], "issuer": ISSUER},
            "waypoints": {"file": str(tmp_path / "lab.waypoints.json")},
            "web": {"assets_dir": str(web_build)},
        }
        sid = f.add_room(room, tmp_path / "lab-map", node_settings=settings)
        f.wait_published(sid, room)
        base = f"http://127.0.0.1:{f.nodes[sid]['port']}"
        yield {"fed": f, "sid": sid, "truth": truth, "k": k, "metric": request.param, "base": base}
    finally:
        f.stop()


def _true_geo(node, p):
    """Where a point of the served copy (its own map units) is on the Earth."""
    return map_pose_to_geopose(RigidPose(np.eye(3), np.asarray(p, float) / node["k"]), node["truth"]).position


def _ecef(g) -> np.ndarray:
    return geodetic_to_ecef(g.lat, g.lon, g.h)


def _screen(b, lat: float, lon: float) -> list[float]:
    """The page coordinates where the world map draws a latitude and longitude (inside the map)."""
    s = b.eval(
        """([lat, lon]) => {
        const m = window.__openflame.node.map2d.map, r = m.getContainer().getBoundingClientRect();
        const c = m.latLngToContainerPoint([lat, lon]);
        return { x: r.left + c.x, y: r.top + c.y, inside: c.x >= 0 && c.y >= 0 && c.x < r.width && c.y < r.height };
    }""",
        [lat, lon],
    )
    assert s["inside"], f"{lat}, {lon} is off the world map"
    return [s["x"], s["y"]]


def _open_page(b, node) -> None:
    b.open(viewport=(1280, 1100))
    b.goto(f"{node['base']}/")
    b.wait("window.__openflame?.node?.ready === true", timeout=60)
    assert b.eval("() => window.__openflame.node.errors") == []
    b.fill("#token", write_token(node["sid"]))


def _find(doc, key: str):
    """The first value under ``key`` anywhere in a JSON document (the manifest's ``map.geo_anchor``
    sits inside the signed envelope)."""
    if isinstance(doc, dict):
        if key in doc:
            return doc[key]
        doc = list(doc.values())
    if isinstance(doc, list):
        for v in doc:
            if (found := _find(v, key)) is not None:
                return found
    return None


def _check_saved(b, node, health0: int, manifest0: int, tolerance_m: float) -> GeoPose:
    """The stored anchor puts every camera of the (now metric) served map where it is on the Earth;
    the map and manifest versions went up; the explorer shows the new manifest's anchor."""
    base, f, sid = node["base"], node["fed"], node["sid"]
    node1 = httpx.get(f"{base}/v1/node").json()
    anchor = GeoPose.model_validate(node1["map"]["geo_anchor"])
    assert node1["map"]["metric_scale"] is True
    cams = np.array([c["t"] for c in httpx.get(f"{base}/v1/map").json()["cameras"]])  # metres now
    err = max(
        float(np.linalg.norm(_ecef(map_pose_to_geopose(RigidPose(np.eye(3), c), anchor).position)
                             - _ecef(_true_geo(node, c * node["k"]))))
        for c in cams
    )  # fmt: skip
    print(f"worst camera under the saved anchor: {err:.4f} m from the truth")
    assert err < tolerance_m, f"the saved anchor puts a camera {err:.3f} m off"
    assert httpx.get(f"{base}/health").json()["map"]["version"] == health0 + 1
    deadline = time.time() + 60
    while (m := httpx.get(f"{base}/v1/node").json()["manifest"]) is None or m["version"] <= manifest0:
        assert time.time() < deadline, f"the manifest stayed at version {manifest0}"
        time.sleep(0.5)
    # The registry's explorer: the service's manifest (signature checked in the browser) carries it.
    b.goto(f"{f.registry_url}/")
    b.wait("window.__openflame?.explorer?.ready === true", timeout=60)
    b.click(f"#svc-list tr[data-id='{sid}']")
    b.wait(f"window.__openflame.explorer.verified['{sid}']")
    assert b.eval(f"() => window.__openflame.explorer.verified['{sid}'].ok") is True
    shown = _find(json.loads(b.call("text", selector="#svc-manifest")), "geo_anchor")
    assert shown is not None, "the explorer's manifest has no geo_anchor"
    assert shown["position"]["lat"] == pytest.approx(anchor.position.lat, abs=1e-9)
    assert shown["position"]["lon"] == pytest.approx(anchor.position.lon, abs=1e-9)
    assert "geo-anchored" in b.call("text", selector="#svc-facts")
    return anchor


def _drag_into_place(b, node, g: dict) -> dict:
    """With "Place by hand" on (placement ``g``): drag the footprint, pressed at its centre, to where
    the centre is on the Earth, then its turn handle onto the true place of the map point it stands
    for, with real mouse events. Returns the placement."""
    c_true = _true_geo(node, b.eval("() => window.__openflame.node.geo.centre"))
    b.eval("() => window.__openflame.node.map2d.map.getContainer().scrollIntoView({ block: 'center' })")
    # 1. Drag the footprint (pressed at its centre) to where the centre is on the Earth.
    b.call("drag", **{"from": _screen(b, g["lat"], g["lon"]), "to": _screen(b, c_true.lat, c_true.lon)}, steps=15)
    g = b.eval("() => window.__openflame.node.geo.place")
    moved = np.linalg.norm(_ecef(c_true) - geodetic_to_ecef(g["lat"], g["lon"], g["h"]))
    assert moved < TOLERANCE_M, f"the dragged centre is {moved:.3f} m off"
    assert g["yaw"] == 0  # a move turns nothing
    # 2. Drag the turn handle onto the true place of the map point it stands for.
    handle = b.eval(
        """() => { let ll = null; window.__openflame.node.map2d.map.eachLayer((l) => {
          if (l.options?.className === "of-place-handle") ll = l.getLatLng(); }); return [ll.lat, ll.lng]; }"""
    )
    h_true = _true_geo(node, b.eval("() => window.__openflame.node.geo.handle_map"))
    b.call("drag", **{"from": _screen(b, *handle), "to": _screen(b, h_true.lat, h_true.lon)}, steps=20)
    g = b.eval("() => window.__openflame.node.geo.place")
    return g


def test_the_footprint_dragged_and_turned_on_the_page_places_the_map(geo_node):
    node, base = geo_node, geo_node["base"]
    health0 = httpx.get(f"{base}/health").json()["map"]["version"]
    node0 = httpx.get(f"{base}/v1/node").json()
    assert node0["map"]["geo_anchor"] is None and node0["map"]["metric_scale"] is node["metric"]
    manifest0 = node0["manifest"]["version"]
    with Browser() as b:
        _open_page(b, node)
        centre = b.eval("() => window.__openflame.node.geo.centre")
        c_true = _true_geo(node, centre)
        b.fill("#geo-h", f"{c_true.h:.3f}")  # the height of the map's centre
        b.fill("#geo-acc", "0.3")
        assert b.eval("() => document.getElementById('geo-place').disabled") is False
        b.click("#geo-place")
        g = b.wait("window.__openflame.node.geo.place", timeout=15)
        assert g["yaw"] == 0 and g["scale"] == 1
        g = _drag_into_place(b, node, g)
        assert g["yaw"] != 0
        if node["metric"]:
            assert g["scale"] == 1
        else:  # the handle's drag stretched the map to metres (map units times 1/SCALE)
            assert g["scale"] == pytest.approx(1 / SCALE, rel=0.03), g
        assert "heading" in b.call("text", selector="#geo-place-info")
        SHOTS.mkdir(parents=True, exist_ok=True)
        shot = f"node-georegistration-drag-{'metric' if node['metric'] else 'scaled'}.png"
        b.screenshot(SHOTS / shot, full_page=True)
        b.click("#geo-save")
        b.wait("document.getElementById('geo-status').dataset.kind === 'ok'", timeout=120)
        saved = b.eval("() => window.__openflame.node.geo.saved")
        assert b.eval("() => window.__openflame.node.errors") == []
        assert saved["version"] == health0 + 1 and saved["rms_residual_m"] == pytest.approx(0.3)
        assert "stated accuracy 0.300 m" in b.call("text", selector="#geo-status")
        assert httpx.get(f"{base}/v1/node").json()["map"]["geo_accuracy_m"] == pytest.approx(0.3)
        assert_clean(b)
        _check_saved(b, node, health0, manifest0, TOLERANCE_M)


def _pick(b, node, spot: list[float]) -> None:
    """One control point: a map point near ``spot`` of the 3D canvas (fractions of its size), then
    the same point's true place on the world map."""
    b.click("#geo-add")
    t = b.eval(NEAREST_MAP_POINT_JS, spot)
    n = b.eval("() => window.__openflame.node.geo.points.length")
    b.call("mouse", x=t["x"], y=t["y"])
    p = b.wait("window.__openflame.node.geo.map", timeout=15)
    g = _true_geo(node, [p["x"], p["y"], p["z"]])
    b.fill("#geo-h", f"{g.h:.3f}")
    b.eval("() => window.__openflame.node.map2d.map.getContainer().scrollIntoView({ block: 'center' })")
    x, y = _screen(b, g.lat, g.lon)
    b.call("mouse", x=x, y=y)
    b.wait(f"window.__openflame.node.geo.points.length === {n + 1}", timeout=15)


def _shown_residuals(b) -> list[float]:
    cells = b.eval("() => [...document.querySelectorAll('#geo-list tr')].map((tr) => tr.lastChild.textContent)")
    assert all(c.endswith(" m") for c in cells), cells
    return [float(c[:-2]) for c in cells]


@pytest.mark.parametrize("geo_node", [True], indirect=True, ids=["metric"])  # the scale: the CLI's test
def test_two_control_points_are_previewed_then_saved(geo_node):
    node, base = geo_node, geo_node["base"]
    health0 = httpx.get(f"{base}/health").json()["map"]["version"]
    manifest0 = httpx.get(f"{base}/v1/node").json()["manifest"]["version"]
    with Browser() as b:
        _open_page(b, node)
        _pick(b, node, [0.25, 0.35])
        assert b.eval("() => document.getElementById('geo-save').disabled") is True  # one point
        _pick(b, node, [0.75, 0.65])
        # The node's fit, not saved: the residuals and RMS shown before "Save placement".
        b.wait("window.__openflame.node.geo.preview !== null", timeout=60)
        prev = b.eval("() => window.__openflame.node.geo.preview")
        assert prev["version"] is None and len(prev["residuals_m"]) == 2
        assert b.eval("() => document.getElementById('geo-rms').dataset.source") == "preview"
        shown = b.eval("() => [...document.querySelectorAll('#geo-list tr')].map((tr) => tr.lastChild.textContent)")
        assert shown == [f"{r:.3f} m" for r in prev["residuals_m"]], shown
        assert f"RMS residual {prev['rms_residual_m']:.3f} m" in b.call("text", selector="#geo-rms")
        assert httpx.get(f"{base}/health").json()["map"]["version"] == health0  # nothing saved yet
        # Placing by hand with the points picked: their residuals under the placement, live.
        c_true = _true_geo(node, b.eval("() => window.__openflame.node.geo.centre"))
        b.fill("#geo-h", f"{c_true.h:.3f}")
        b.click("#geo-place")
        g = b.wait("window.__openflame.node.geo.place", timeout=15)
        assert b.eval("() => document.getElementById('geo-rms').dataset.source") == "placement"
        start = _shown_residuals(b)
        assert len(start) == 2 and max(start) > 1.0, start  # the start (the view's centre, heading east) is off
        _drag_into_place(b, node, g)
        placed = _shown_residuals(b)
        assert max(placed) < TOLERANCE_M, placed  # dragged into place, the points agree: shown as it moved
        assert httpx.get(f"{base}/health").json()["map"]["version"] == health0
        b.click("#geo-place")  # back to the control points' fit
        assert b.eval("() => window.__openflame.node.geo.place") is None
        assert b.eval("() => document.getElementById('geo-rms').dataset.source") == "preview"
        assert b.eval("() => document.getElementById('geo-save').disabled") is False
        b.click("#geo-save")
        b.wait("document.getElementById('geo-status').dataset.kind === 'ok'", timeout=120)
        saved = b.eval("() => window.__openflame.node.geo.saved")
        assert b.eval("() => window.__openflame.node.errors") == []
        assert saved["version"] == health0 + 1
        assert saved["rms_residual_m"] == pytest.approx(prev["rms_residual_m"], abs=1e-9)
        assert httpx.get(f"{base}/v1/node").json()["map"]["geo_accuracy_m"] == pytest.approx(saved["rms_residual_m"])
        anchor = _check_saved(b, node, health0, manifest0, TOLERANCE_M)
        print(f"two control points: RMS residual {saved['rms_residual_m']:.4f} m; anchor {anchor.position}")
