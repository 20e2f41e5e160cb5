"""``openflame node georegister MAP --control-points FILE`` on the generated building.

The building frame is East-North-Up at the testbed's anchor, so every point of the lab map has a
true latitude, longitude and height. Control points (map coordinates and their WGS 84 position)
place the map; the anchor saved in the map's next version must put map points where they are on
the Earth (within 1 cm here: the control points are exact), with the residual reported. A file
with latitude and longitude swapped is refused; a map without metric scale (the re-scan) is
scaled to metres and its waypoints with it.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from openflame.node.bundle import MapBundle
from openflame.node.georegister import ControlPointError, read_control_points
from openflame.node.versions import resolve
from openflame.node.waypoints import default_path
from openflame.protocol.pose import RigidPose, geodetic_to_ecef, map_pose_to_geopose
from openflame.testbed import living
from openflame.testbed.federation import ANCHOR

from .helpers import lab_geo, lab_points


def _ecef_error(anchor, map_points: np.ndarray, true_lla: list[tuple[float, float, float]]) -> float:
    worst = 0.0
    for p, t in zip(map_points, true_lla, strict=True):
        g = map_pose_to_geopose(RigidPose(np.eye(3), p), anchor).position
        worst = max(worst, float(np.linalg.norm(geodetic_to_ecef(g.lat, g.lon, g.h) - geodetic_to_ecef(*t))))
    return worst


def _csv(path, xyz, lla, swap=False):
    lines = ["# control points of the lab", "x,y,z,lat,lon,h"]
    for p, (la, lo, h) in zip(xyz, lla, strict=True):
        a, b = (lo, la) if swap else (la, lo)
        lines.append(f"{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{a:.10f},{b:.10f},{h:.4f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "openflame.cli", "node", "georegister", *map(str, args)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_control_points_place_the_map_within_a_centimetre(tmp_path):
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    B, M = lab_points()
    lla = [lab_geo(p) for p in B]
    r = _cli(lab, "--control-points", _csv(tmp_path / "cp.csv", M[:4], lla[:4]), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["version"] == 2 and resolve(lab).version == 2 and res["rms_residual_m"] < 0.005
    m = MapBundle(lab)
    assert m.meta.geo_anchor is not None and m.meta.geo_accuracy_m == pytest.approx(res["rms_residual_m"])
    assert m.meta.frame_id == "lab-scan" and m.meta.metric_scale
    # The fifth point was not a control point: the anchor puts it where it is.
    assert _ecef_error(m.meta.geo_anchor, M, lla) < 0.01


def test_swapped_latitude_and_longitude_are_refused(tmp_path):
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    B, M = lab_points()
    lla = [lab_geo(p) for p in B]
    r = _cli(lab, "--control-points", _csv(tmp_path / "cp.csv", M, lla, swap=True))
    assert r.returncode == 2 and "RMS residual" in r.stderr, r.stderr
    assert resolve(lab).version == 1  # nothing written


def test_too_few_or_collinear_points_and_bad_files_are_refused(tmp_path):
    B, M = lab_points()
    lla = [lab_geo(p) for p in B]
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    r = _cli(lab, "--control-points", _csv(tmp_path / "two.csv", M[:2], lla[:2]))
    assert r.returncode == 2 and "at least 3" in r.stderr
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    r = _cli(lab, "--control-points", _csv(tmp_path / "line.csv", line, [lab_geo(p) for p in line]))
    assert r.returncode == 2 and "line" in r.stderr
    (tmp_path / "bad.csv").write_text("x,y,lat\n1,2,3\n")
    with pytest.raises(ControlPointError, match="header lacks"):
        read_control_points(tmp_path / "bad.csv")
    (tmp_path / "bad.json").write_text(json.dumps({"points": [{"map": [0, 0], "lat": 91, "lon": 0}]}))
    with pytest.raises(ControlPointError):
        read_control_points(tmp_path / "bad.json")


def test_a_map_without_scale_is_scaled_to_metres_with_its_waypoints(tmp_path):
    new = living.copy_map(living.rescan_map(), tmp_path / "rescan")
    S = living.rescan_frame()
    B, M = lab_points()
    X = M @ S[:3, :3].T + S[:3, 3]  # the points in the re-scan's frame (scale 0.4)
    lla = [lab_geo(p) for p in B]
    t = "2026-12-23T00:00:00.000000Z"
    default_path(new).write_text(json.dumps({"format": "openflame-waypoints/1", "frame_id": "lab-rescan", "waypoints": [
        {"id": "door-lab", "name": "Door", "kind": "door", "position": dict(zip("xyz", map(float, X[4]), strict=True)),
         "created": t, "updated": t}]}))  # fmt: skip
    pts = {
        "points": [
            {"map": list(map(float, p)), "lat": g[0], "lon": g[1], "h": g[2]}
            for p, g in zip(X[:4], lla[:4], strict=True)
        ]
    }
    (tmp_path / "cp.json").write_text(json.dumps(pts))
    r = _cli(new, "--control-points", tmp_path / "cp.json", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["scale"] == pytest.approx(1 / living.RESCAN_SCALE, rel=1e-6) and res["waypoints_scaled"] == 1
    m = MapBundle(new)
    assert m.meta.metric_scale and m.meta.version == 2
    doc = json.loads(default_path(new).read_text())
    door = np.array([doc["waypoints"][0]["position"][k] for k in "xyz"])
    assert _ecef_error(m.meta.geo_anchor, X * res["scale"], lla) < 0.01
    assert _ecef_error(m.meta.geo_anchor, door[None], [lla[4]]) < 0.01


def test_over_http_with_the_write_token_the_served_map_is_placed_and_swapped_in(tmp_path):
    from fastapi.testclient import TestClient

    from openflame.node.config import NodeSettings
    from openflame.node.server import create_app

    from .helpers import KEY, WP, bearer

    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    B, M = lab_points()
    lla = [lab_geo(p) for p in B]
    access = {"issuer_keys": [KEY.public_key.public_hex], "issuer": "https://id.lab.example"}
    s = NodeSettings(map=lab, service_id="lab", web={"enabled": False}, map_watch_s=0, access=access)
    body = {"control_points": [{"map": list(map(float, p)), "lat": g[0], "lon": g[1], "h": g[2]}
                               for p, g in zip(M[:4], lla[:4], strict=True)]}  # fmt: skip
    with TestClient(create_app(s)) as c:
        c.post("/v1/waypoints", json=WP, headers=bearer()).raise_for_status()
        assert c.get("/v1/waypoints.geojson").status_code == 404  # no anchor yet
        assert c.post("/v1/map/georegistration", json=body).status_code == 401
        assert c.post("/v1/map/georegistration", json=body, headers=bearer(scope="read")).status_code == 403
        bad = c.post("/v1/map/georegistration", json={"control_points": body["control_points"][:2]}, headers=bearer())
        assert bad.status_code == 422 and "at least 3" in bad.json()["message"]
        both = c.post("/v1/map/georegistration", json={**body, "anchor": ANCHOR.model_dump(mode="json")},
                      headers=bearer())  # fmt: skip
        assert both.status_code == 422
        r = c.post("/v1/map/georegistration", json=body, headers=bearer())
        assert r.status_code == 200, r.text
        assert r.json()["version"] == 2 and r.json()["rms_residual_m"] < 0.005
        assert c.get("/health").json()["map"]["version"] == 2  # swapped in at once
        gj = c.get("/v1/waypoints.geojson")
        assert gj.status_code == 200
        lon, lat, h = gj.json()["features"][0]["geometry"]["coordinates"]
        p = np.array([WP["position"][k] for k in "xyz"])
        assert _ecef_error(MapBundle(lab).meta.geo_anchor, p[None], [(lat, lon, h)]) < 1e-6
        # Placed by hand (a footprint dragged on the page): the anchor as given, its stated accuracy.
        placed = {"anchor": MapBundle(lab).meta.geo_anchor.model_dump(mode="json"), "accuracy_m": 0.5}
        r = c.post("/v1/map/georegistration", json=placed, headers=bearer())
        assert r.status_code == 200 and r.json()["version"] == 3
        assert MapBundle(lab).meta.geo_accuracy_m == 0.5


def _declare_up(lab, up) -> None:
    """Write the map's up axis into the served version's metadata (the copy's own file)."""
    meta_path = resolve(lab).path / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["up"] = dict(zip("xyz", map(float, up), strict=True))
    meta_path.unlink()
    meta_path.write_text(json.dumps(meta))


def _room_up() -> np.ndarray:
    """The lab map's up axis: the building's +z (ENU up at the anchor) in the room frame."""
    room = living.lab(living.building())
    return np.linalg.inv(room.T_B_M)[:3, :3] @ np.array([0.0, 0.0, 1.0])


def test_two_points_place_a_gravity_aligned_map_about_the_vertical(tmp_path):
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    B, M = lab_points()
    lla = [lab_geo(p) for p in B]
    two = _csv(tmp_path / "two.csv", M[[0, 2]], [lla[0], lla[2]])
    r = _cli(lab, "--control-points", two)
    assert r.returncode == 2 and "at least 3" in r.stderr  # no map.up: two points cannot fix the tilt
    _declare_up(lab, _room_up())
    r = _cli(lab, "--control-points", two, "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert len(res["residuals_m"]) == 2 and res["rms_residual_m"] < 0.005
    # The three points that were not control points land where they are on the Earth.
    assert _ecef_error(MapBundle(lab).meta.geo_anchor, M, lla) < 0.01


def test_two_points_with_the_up_axis_flipped_misplace_the_map(tmp_path):
    # The convention check: an up axis pointing down turns the map upside down about the line
    # between the points; the other points then land metres off (or the fit is refused).
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    B, M = lab_points()
    lla = [lab_geo(p) for p in B]
    _declare_up(lab, -_room_up())
    r = _cli(
        lab, "--control-points", _csv(tmp_path / "two.csv", M[[0, 2]], [lla[0], lla[2]]), "--json", "--max-rms", "1000"
    )
    assert r.returncode == 0, r.stderr
    assert _ecef_error(MapBundle(lab).meta.geo_anchor, M, lla) > 0.5


def test_two_points_scale_a_map_without_metric_scale(tmp_path):
    new = living.copy_map(living.rescan_map(), tmp_path / "rescan")
    S = living.rescan_frame()
    B, M = lab_points()
    X = M @ S[:3, :3].T + S[:3, 3]
    lla = [lab_geo(p) for p in B]
    up = S[:3, :3] @ _room_up()
    _declare_up(new, up / np.linalg.norm(up))
    r = _cli(new, "--control-points", _csv(tmp_path / "two.csv", X[[0, 2]], [lla[0], lla[2]]), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["scale"] == pytest.approx(1 / living.RESCAN_SCALE, rel=1e-4)
    assert _ecef_error(MapBundle(new).meta.geo_anchor, X * res["scale"], lla) < 0.01


def test_the_dry_run_previews_the_fit_and_a_placed_anchor_scales_a_map_without_scale(tmp_path):
    from fastapi.testclient import TestClient

    from openflame.node.config import NodeSettings
    from openflame.node.server import create_app

    from .helpers import KEY, bearer

    new = living.copy_map(living.rescan_map(), tmp_path / "rescan")
    S = living.rescan_frame()
    B, M = lab_points()
    X = M @ S[:3, :3].T + S[:3, 3]
    lla = [lab_geo(p) for p in B]
    access = {"issuer_keys": [KEY.public_key.public_hex], "issuer": "https://id.lab.example"}
    s = NodeSettings(map=new, service_id="lab", web={"enabled": False}, map_watch_s=0, access=access)
    cps = [
        {"map": list(map(float, p)), "lat": g[0], "lon": g[1], "h": g[2]} for p, g in zip(X[:4], lla[:4], strict=True)
    ]
    with TestClient(create_app(s)) as c:
        r = c.post("/v1/map/georegistration", json={"control_points": cps, "dry_run": True}, headers=bearer())
        assert r.status_code == 200, r.text
        prev = r.json()
        assert prev["version"] is None and len(prev["residuals_m"]) == 4 and prev["rms_residual_m"] < 0.005
        assert prev["scale"] == pytest.approx(1 / living.RESCAN_SCALE, rel=1e-6)
        assert c.get("/health").json()["map"]["version"] == 1  # nothing saved
        # Placed by hand: the page's anchor and scale (here the preview's) go into version 2.
        placed = {"anchor": prev["anchor"], "accuracy_m": 0.2}
        r = c.post("/v1/map/georegistration", json=placed, headers=bearer())
        assert r.status_code == 422 and "scale" in r.json()["message"]
        r = c.post("/v1/map/georegistration", json={**placed, "scale": prev["scale"]}, headers=bearer())
        assert r.status_code == 200, r.text
        assert r.json()["version"] == 2 and r.json()["scale"] == pytest.approx(prev["scale"])
        m = MapBundle(new)
        assert m.meta.metric_scale and m.meta.geo_accuracy_m == 0.2
        assert _ecef_error(m.meta.geo_anchor, X * prev["scale"], lla) < 0.01
