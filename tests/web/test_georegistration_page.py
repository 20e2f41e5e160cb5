"""Geo-registration on the node page (docs/node-guide.md), in Debian's Chromium: the lab's map with its geo
anchor taken away is served by a node of the demo federation; the organization, with its write
token, picks four control points on the page (a spot of the 3D map by a click on its canvas, the
same spot on the world map by a click on the Leaflet map: its true latitude and longitude, from the
building's known placement) and saves. The anchor the node stores must put the map's cameras
within 25 cm of where they are on the Earth, the map version (health) and the manifest version go
up, the page shows the residuals and draws the map's footprint where it truly lies. The demo map
itself (the shared cache) is copied, never written."""

from __future__ import annotations

import json
import shutil
import time

import httpx
import numpy as np
import pytest

from openflame.protocol.pose import GeoPose, RigidPose, geodetic_to_ecef, map_pose_to_geopose
from openflame.testbed.browser import Browser
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation
from tests.web.conftest import ISSUER, ISSUER_KEY, SHOTS, write_token
from tests.web.helpers import assert_clean
from tests.web.nodepage import NEAREST_MAP_POINT_JS

TOLERANCE_M = 0.25  # a click on the world map is about 3 cm a pixel at the page's zoom; the 3D pick is a map point


@pytest.fixture(scope="module")
def geo_node(tmp_path_factory, building, demo_maps, web_build):
    work = tmp_path_factory.mktemp("web-geo")
    room = building.rooms[0]
    lab = work / "lab-map"
    shutil.copytree(demo_maps[room.name], lab, symlinks=True)
    meta = json.loads((lab / "metadata.json").read_text())
    truth = GeoPose.model_validate(meta["geo_anchor"])
    meta["geo_anchor"] = None  # a map not yet placed on the Earth
    (lab / "metadata.json").unlink()  # the copy's own file (never the cache's, were it a link)
    (lab / "metadata.json").write_text(json.dumps(meta))
    f = LocalFederation(work / "fed", DEMO_NODE_ENV, doh=False).start()
    try:
        settings = {
            "access": {"issuer_keys": [ISSUER_KEY.public_key.public_hex], "issuer": ISSUER},
            "waypoints": {"file": str(work / "lab.waypoints.json")},
            "web": {"assets_dir": str(web_build)},
        }
        sid = f.add_room(room, lab, node_settings=settings)
        f.wait_published(sid, room)
        yield {"fed": f, "sid": sid, "truth": truth, "map": lab, "base": f"http://127.0.0.1:{f.nodes[sid]['port']}"}
    finally:
        f.stop()


def _ecef(g) -> np.ndarray:
    return geodetic_to_ecef(g.lat, g.lon, g.h)


def _geo(p: np.ndarray, anchor: GeoPose):
    return map_pose_to_geopose(RigidPose(np.eye(3), np.asarray(p, float)), anchor).position


def test_control_points_picked_on_the_page_place_the_map(geo_node):
    base, truth, sid = geo_node["base"], geo_node["truth"], geo_node["sid"]
    health0 = httpx.get(f"{base}/health").json()["map"]["version"]
    node0 = httpx.get(f"{base}/v1/node").json()
    assert node0["map"]["geo_anchor"] is None
    manifest0 = node0["manifest"]["version"]
    with Browser() as b:
        b.open(viewport=(1280, 1100))
        b.goto(f"{base}/")
        b.wait("window.__openflame?.node?.ready === true", timeout=60)
        assert b.eval("() => window.__openflame.node.errors") == []
        assert "none (map coordinates only)" in b.call("text", selector="#mapstats")
        b.fill("#token", write_token(sid))
        # Four map points drawn near four spots of the canvas, far apart (not on one line); the
        # screen positions are read after each press (which may scroll), the canvas scrolled into view.
        picked = []
        for k, spot in enumerate([[0.3, 0.3], [0.7, 0.3], [0.7, 0.7], [0.3, 0.7]]):
            b.click("#geo-add")
            t = b.eval(NEAREST_MAP_POINT_JS, spot)
            b.call("mouse", x=t["x"], y=t["y"])
            p = b.wait("window.__openflame.node.geo.map", timeout=15)
            assert p["kind"] == "point", p
            g = _geo(np.array([p["x"], p["y"], p["z"]]), truth)
            b.fill("#geo-h", f"{g.h:.3f}")
            # The same spot on the world map: where Leaflet draws that latitude and longitude.
            s = b.eval(
                """([lat, lon]) => {
                const m = window.__openflame.node.map2d.map;
                m.getContainer().scrollIntoView({ block: "center" });
                const r = m.getContainer().getBoundingClientRect();
                const c = m.latLngToContainerPoint([lat, lon]);
                return { x: r.left + c.x, y: r.top + c.y, w: r.width, h: r.height, cx: c.x, cy: c.y };
            }""",
                [g.lat, g.lon],
            )
            assert 0 <= s["cx"] < s["w"] and 0 <= s["cy"] < s["h"], f"control point {k + 1} is off the world map: {s}"
            b.call("mouse", x=s["x"], y=s["y"])
            b.wait(f"window.__openflame.node.geo.points.length === {k + 1}", timeout=15)
            picked.append(p)
        rows = b.eval("() => window.__openflame.node.geo.points")
        assert len(rows) == 4 and all(r["residual_m"] is None for r in rows)
        b.click("#geo-save")
        b.wait("document.getElementById('geo-status').dataset.kind === 'ok'", timeout=120)
        saved = b.eval("() => window.__openflame.node.geo.saved")
        assert b.eval("() => window.__openflame.node.errors") == []
        assert saved["version"] == health0 + 1 and len(saved["residuals_m"]) == 4
        assert saved["rms_residual_m"] < TOLERANCE_M, saved
        # The residuals are shown, one a row, and the status names the RMS as the stated accuracy.
        shown = b.eval("() => [...document.querySelectorAll('#geo-list tr')].map((tr) => tr.lastChild.textContent)")
        assert shown == [f"{r:.3f} m" for r in saved["residuals_m"]], shown
        assert f"RMS residual {saved['rms_residual_m']:.3f} m" in b.call("text", selector="#geo-status")

        # The stored anchor puts the map's cameras where they are on the Earth.
        node1 = httpx.get(f"{base}/v1/node").json()
        anchor = GeoPose.model_validate(node1["map"]["geo_anchor"])
        assert node1["map"]["geo_accuracy_m"] == pytest.approx(saved["rms_residual_m"])
        cams = np.array([c["t"] for c in httpx.get(f"{base}/v1/map").json()["cameras"]])
        err = max(float(np.linalg.norm(_ecef(_geo(c, anchor)) - _ecef(_geo(c, truth)))) for c in cams)
        assert err < TOLERANCE_M, f"the saved anchor puts a camera {err:.3f} m off"
        assert httpx.get(f"{base}/health").json()["map"]["version"] == health0 + 1
        deadline = time.time() + 60
        while (m := httpx.get(f"{base}/v1/node").json()["manifest"]) is None or m["version"] <= manifest0:
            assert time.time() < deadline, f"the manifest stayed at version {manifest0}"
            time.sleep(0.5)

        # The page shows the new placement: the anchor in the map's facts and the footprint (its
        # cameras under the new anchor) drawn where the cameras truly are.
        b.wait("!document.getElementById('mapstats').textContent.includes('none (map coordinates only)')")
        facts = b.call("text", selector="#mapstats")
        assert f"{anchor.position.lat:.6f}" in facts and f"version{health0 + 1}" in facts.replace(" ", ""), facts
        dots = b.eval(
            """() => {
            const out = [];
            window.__openflame.node.map2d.map.eachLayer((l) => {
              if (l.options?.className === "of-footprint") { const ll = l.getLatLng(); out.push([ll.lat, ll.lng]); }
            });
            return out;
        }"""
        )
        assert len(dots) == len(cams)
        # Metres east and north of the true anchor, for the drawn dots and the true camera centres.
        lat0, lon0 = truth.position.lat, truth.position.lon
        k_n, k_e = 111_030.0, 111_030.0 * np.cos(np.radians(lat0))
        drawn = np.array([[(lo - lon0) * k_e, (la - lat0) * k_n] for la, lo in dots])
        true = np.array([[(g.lon - lon0) * k_e, (g.lat - lat0) * k_n] for g in (_geo(c, truth) for c in cams)])
        d = np.linalg.norm(drawn[:, None] - true[None], axis=2)
        assert d.min(axis=1).max() < TOLERANCE_M and d.min(axis=0).max() < TOLERANCE_M, d.min(axis=1)
        time.sleep(3.5)  # the page's second look at the manifest (the registrar's new version)
        SHOTS.mkdir(parents=True, exist_ok=True)
        b.screenshot(SHOTS / "node-georegistration.png", full_page=True)
        assert_clean(b)
