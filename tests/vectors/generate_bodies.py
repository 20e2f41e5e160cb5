"""The server bodies' vectors: the node's scan API (scan_bodies.json), the geo-registration request
and answer (georegistration_bodies.json), the /health answers (health_bodies.json), protocol
sections 20-22, and the waypoint writes' answers (waypoint_writes.json, section 18).
``generate.py`` writes them with the others; each valid body is checked here by its model and
written back unchanged (keys a body leaves out stay out: a scan job's), each invalid one refused
naming the field. ``invalid_text`` holds JSON texts that JSON itself refuses (NaN, Infinity):
every reader refuses them."""

from __future__ import annotations

import json
import math

from pydantic import BaseModel, ValidationError

Cases = list[tuple[str, object, str]]


def _cases(models: dict[str, type[BaseModel]], valid: list[tuple[str, dict]], invalid: Cases, texts: Cases) -> dict:
    from tests.vectors.generate import _body_cases

    refused = []
    for kind, text, word in texts:
        try:
            models[kind].model_validate_json(text)  # type: ignore[arg-type]
        except ValidationError as e:
            assert word in str(e), (word, str(e))
            refused.append({"kind": kind, "text": text, "error": word})
        else:  # pragma: no cover
            raise AssertionError(f"accepted: {kind} {word}")
    return {**_body_cases(valid, invalid, models, exclude_unset=True), "invalid_text": refused}  # type: ignore[arg-type]


def _nan(body: dict, path: list[str | int], token: str = "NaN") -> str:
    """``body`` as JSON text with the number at ``path`` written as ``token`` (not JSON)."""
    mark = 123456.789012
    d = json.loads(json.dumps(body))
    x = d
    for k in path[:-1]:
        x = x[k]
    x[path[-1]] = mark
    return json.dumps(d).replace(repr(mark), token)


def scan_vectors() -> dict:
    from openflame.protocol.scans import FrameStored, GpsStored, ScanFrame, ScanGps, ScanJob, ScanStatus

    c, s = math.cos(0.3), math.sin(0.3)
    T = [[c, -s, 0.0, 0.25], [s, c, 0.0, -1.5], [0.0, 0.0, 1.0, 1.6], [0.0, 0.0, 0.0, 1.0]]
    frame = {"transform_matrix": T, "fl_x": 500.0, "fl_y": 500.0, "cx": 320.0, "cy": 240.0, "w": 640, "h": 480,
             "t": 12.25}  # fmt: skip
    bare = {k: v for k, v in frame.items() if k != "t"}
    gps = {"fixes": [{"t": 1798000000.5, "lat": 40.4433, "lon": -79.9436, "accuracy_m": 4.5},
                     {"t": 1798000001.5, "lat": 40.4434, "lon": -79.9435, "accuracy_m": 3.0, "alt": 281.25}]}
    limits = {"max_frames": 200, "max_frame_bytes": 2000000, "max_scan_bytes": 200000000}
    building = {"state": "building", "stage": "matching features", "frames": 24, "started": 1798000000.25}
    done = {**building, "state": "done", "stage": "done", "map": "/srv/maps/lab.scans/0123456789abcdef/map",
            "images": 24, "points3D": 9120, "finished": 1798000100.75}  # fmt: skip
    failed = {**building, "state": "failed", "stage": "failed", "error": "RuntimeError: no map from two frames",
              "finished": 1798000010.0}  # fmt: skip
    status = {"id": "0123456789abcdef", "frames": [0, 1, 2, 4], "bytes": 112233, "gps_fixes": 2, "limits": limits,
              "job": {"state": "recording"}}  # fmt: skip
    mirror = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    sheared = [[1.0, 0.1, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
    invalid: Cases = [
        ("frame", {k: v for k, v in frame.items() if k != "fl_x"}, "fl_x"),
        ("frame", {**frame, "K": [1.0]}, "K"),
        ("frame", {**frame, "transform_matrix": T[:3]}, "4x4 rigid transform"),
        ("frame", {**frame, "transform_matrix": [*T[:3], [0.0, 0.0, 1.0, 1.0]]}, "4x4 rigid transform"),
        ("frame", {**frame, "transform_matrix": mirror}, "not a rotation"),
        ("frame", {**frame, "transform_matrix": sheared}, "not a rotation"),
        ("frame", {**frame, "transform_matrix": "identity"}, "transform_matrix"),
        ("frame", {**frame, "fl_x": 0.0}, "fl_x"),
        ("frame", {**frame, "cx": 2e6}, "cx"),
        ("frame", {**frame, "w": 8193}, "w"),
        ("frame", {**frame, "h": 480.5}, "h"),
        ("frame", {**frame, "t": [1.0]}, "t"),
        ("gps", {"fixes": [{**gps["fixes"][0], "lat": 91.0}]}, "fixes.0.lat"),
        ("gps", {"fixes": [{**gps["fixes"][0], "lon": -180.5}]}, "fixes.0.lon"),
        ("gps", {"fixes": [{**gps["fixes"][0], "accuracy_m": -1.0}]}, "fixes.0.accuracy_m"),
        ("gps", {"fixes": [gps["fixes"][0], {**gps["fixes"][1], "speed": 1.0}]}, "fixes.1.speed"),
        ("gps", {"fixes": {"t": 1.0}}, "fixes"),
        ("gps", {}, "fixes"),
        ("status", {**status, "id": "../../etc/passwd"}, "id"),
        ("status", {**status, "id": "0123456789ABCDEF"}, "id"),
        ("status", {**status, "bytes": -1}, "bytes"),
        ("status", {**status, "frames": ["0"]}, "frames.0"),
        ("status", {**status, "limits": {**limits, "max_frames": "200"}}, "limits.max_frames"),
        ("status", {k: v for k, v in status.items() if k != "job"}, "job"),
        ("status", {**status, "job": {"state": "paused"}}, "job.state"),
        ("status", {**status, "job": {}}, "job.state"),
        ("status", {**status, "job": {**failed, "error": "x" * 1001}}, "job.error"),
        ("status", {**status, "owner": "me"}, "owner"),
        ("job", {**building, "stage": "s" * 201}, "stage"),
        ("job", {**building, "frames": -2}, "frames"),
        ("job", {**done, "points3D": 1.5}, "points3D"),
        ("job", {**done, "log": []}, "log"),
        ("stored", {"index": 3, "frames": 4}, "bytes"),
        ("stored", {"index": -1, "frames": 4, "bytes": 10}, "index"),
        ("gps_stored", {"gps_fixes": True}, "gps_fixes"),
    ]
    texts: Cases = [
        ("frame", _nan(frame, ["transform_matrix", 0, 3]), "transform_matrix.0.3"),
        ("frame", _nan(frame, ["t"]), "t"),
        ("frame", _nan(frame, ["fl_x"], "Infinity"), "fl_x"),
        ("gps", _nan(gps, ["fixes", 0, "t"]), "fixes.0.t"),
        ("gps", _nan(gps, ["fixes", 1, "alt"], "-Infinity"), "fixes.1.alt"),
        ("job", _nan(building, ["started"]), "started"),
    ]
    valid = [("frame", frame), ("frame", bare), ("frame", {**frame, "w": 16, "h": 8192}), ("gps", gps),
             ("gps", {"fixes": []}), ("status", status), ("status", {**status, "frames": [], "bytes": 0, "job": done}),
             ("status", {**status, "job": failed}), ("job", building), ("job", {**done, "images": None,
             "points3D": None}), ("stored", {"index": 3, "frames": 4, "bytes": 112233}),
             ("gps_stored", {"gps_fixes": 2})]  # fmt: skip
    models = {"frame": ScanFrame, "gps": ScanGps, "status": ScanStatus, "job": ScanJob, "stored": FrameStored,
              "gps_stored": GpsStored}  # fmt: skip
    return {"description": "the node's scan API, protocol section 20: the X-OpenFLAME-Frame header (kind frame), "
            "PUT /v1/scans/{id}/gps's body (gps), a scan's status (status), a build job (job), a stored frame "
            "(stored), the fixes kept (gps_stored): accepted as they are (keys left out stay out), refused naming "
            "the field; invalid_text: JSON texts with NaN or Infinity, refused",
            **_cases(models, valid, invalid, texts)}


def georegistration_vectors() -> dict:
    from openflame.protocol.georegistration import GeoRegistration, GeoRegistrationIn

    anchor = {"position": {"lat": 40.44334775957874, "lon": -79.94352787473673, "h": 279.7410061964765},
              "quaternion": {"x": 6.274049734038315e-07, "y": 9.73282798242223e-08, "z": -0.8461164931253182,
                             "w": 0.5329980113104648}}  # fmt: skip
    cps = [{"map": [0.5, 1.0, 0.0], "lat": 40.4433, "lon": -79.9436, "h": 279.5},
           {"map": [4.0, 1.0, 0.3], "lat": 40.44331, "lon": -79.94355, "h": 279.8},
           {"map": [4.0, 6.0, 2.5], "lat": 40.44336, "lon": -79.94352},
           {"map": [0.5, 6.0, 1.0], "lat": 40.44338, "lon": -79.94358, "h": 280.5}]  # fmt: skip
    fit = {"version": 2, "anchor": anchor, "rms_residual_m": 0.0123, "residuals_m": [0.01, 0.015, 0.0091, 0.0134],
           "scale": 1.0, "waypoints_scaled": 0}  # fmt: skip
    dry = {**fit, "version": None}
    placed = {**fit, "version": 3, "rms_residual_m": 0.5, "residuals_m": [], "scale": 2.5, "waypoints_scaled": 4}
    bad_q = {**anchor, "quaternion": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 2.0}}
    invalid: Cases = [
        ("request", {"control_points": [{**cps[0], "map": [0.5, 1.0]}]}, "control_points.0.map"),
        ("request", {"control_points": [{**cps[0], "lat": 95.0}]}, "control_points.0.lat"),
        ("request", {"control_points": [cps[0], {**cps[1], "lon": 200.0}]}, "control_points.1.lon"),
        ("request", {"control_points": [{**cps[0], "name": "door"}]}, "control_points.0.name"),
        ("request", {"control_points": cps, "max_rms_m": 0.0}, "max_rms_m"),
        ("request", {"control_points": cps, "max_rms_m": 1001.0}, "max_rms_m"),
        ("request", {"anchor": anchor, "accuracy_m": -0.5}, "accuracy_m"),
        ("request", {"anchor": anchor, "scale": 0.0}, "scale"),
        ("request", {"anchor": bad_q}, "unit quaternion"),
        ("request", {"anchor": {"position": anchor["position"]}}, "anchor.quaternion"),
        ("request", {"control_points": "all of them"}, "control_points"),
        ("request", {"control_points": cps, "dry_run": "yes please"}, "dry_run"),
        ("request", {"control_points": cps, "commit": True}, "commit"),
        ("answer", {k: v for k, v in fit.items() if k != "scale"}, "scale"),
        ("answer", {**fit, "version": 0}, "version"),
        ("answer", {**fit, "rms_residual_m": -0.1}, "rms_residual_m"),
        ("answer", {**fit, "residuals_m": ["0.01"]}, "residuals_m.0"),
        ("answer", {**fit, "scale": 0.0}, "scale"),
        ("answer", {**fit, "waypoints_scaled": -1}, "waypoints_scaled"),
        ("answer", {**fit, "anchor": bad_q}, "unit quaternion"),
        ("answer", {**fit, "path": "/srv/maps/lab/v0002"}, "path"),
        ("answer", {**fit, "version": "2"}, "version"),
    ]
    texts: Cases = [
        ("request", _nan({"control_points": cps}, ["control_points", 0, "map", 1]), "control_points.0.map.1"),
        ("request", _nan({"control_points": cps}, ["control_points", 1, "h"], "Infinity"), "control_points.1.h"),
        ("request", _nan({"anchor": anchor, "accuracy_m": 0.5}, ["anchor", "position", "h"]), "not finite"),
        ("answer", _nan(fit, ["rms_residual_m"]), "rms_residual_m"),
        ("answer", _nan(fit, ["residuals_m", 2], "Infinity"), "residuals_m.2"),
    ]
    valid = [("request", {"control_points": cps}), ("request", {"control_points": cps[:2], "dry_run": True,
             "max_rms_m": 0.25}), ("request", {"anchor": anchor, "accuracy_m": 0.5}), ("request", {"anchor": anchor,
             "accuracy_m": 0.5, "scale": 2.5}), ("request", {"control_points": None, "anchor": anchor, "scale": None}),
             ("answer", fit), ("answer", dry), ("answer", placed)]  # fmt: skip
    return {"description": "POST /v1/map/georegistration, protocol section 21: the request (kind request; which of "
            "control points and anchor, and how many points, the node checks) and the answer (kind answer): "
            "accepted as they are, refused naming the field; invalid_text: JSON texts with NaN or Infinity, refused",
            **_cases({"request": GeoRegistrationIn, "answer": GeoRegistration}, valid, invalid, texts)}  # fmt: skip


def health_vectors() -> dict:
    from openflame.protocol.health import NodeHealth, RegistryHealth

    admission = {"inflight": 2, "queued": 2, "per_client": 2, "wait_s": 5.0, "running": 1, "waiting": 0,
                 "refused": {"queue_full": 0, "client_share": 3, "wait": 0, "early": 1}}  # fmt: skip
    registrar = {"registry": "https://registry.example.org", "registered": True, "lease_expires_at": 1798003600.5,
                 "last_error": None, "register": 1, "renew": 12, "deregister": 0, "errors": 2,
                 "updates": 1}  # fmt: skip
    node = {"status": "ok", "map": {"version": 3, "frame_id": "lab-scan", "metric_scale": True, "images": 18,
            "points3D": 7130}, "conf": "sift", "place_gate": 0.42, "confidence_method": "inlier-logistic",
            "masking": "people", "access": "token", "privacy": {"stores_images": True, "retention_days": 7},
            "registration": registrar, "admission": admission}  # fmt: skip
    alone = {**node, "map": {**node["map"], "version": None, "metric_scale": False}, "place_gate": None,
             "masking": None, "access": "public", "privacy": {"stores_images": False, "retention_days": 0},
             "registration": None}  # fmt: skip
    dns = {"zones": 1026, "services": 3, "cursor": 17, "skipped": [{"service_id": "far", "reason": "no cells"}],
           "legacy_pending": False, "signed": True}  # fmt: skip
    publication = {"role": "publisher", "published": 4, "cursor": 17, "generation": 5, "services": 3,
                   "last_error": None, "skipped": [{"service_id": "far", "reason": "no cells"}], "dns": dns}
    registry = {"status": "ok", "publication": publication, "organizations": 2, "services_live": 4}
    standby = {**registry, "publication": {"role": "standby", "published": 0, "cursor": None, "generation": None,
               "services": None, "last_error": "the publication lease is held by another registry", "skipped": []}}
    invalid: Cases = [
        ("node", {**node, "status": "degraded"}, "status"),
        ("node", {k: v for k, v in node.items() if k != "admission"}, "admission"),
        ("node", {**node, "map": {**node["map"], "points3D": -1}}, "map.points3D"),
        ("node", {**node, "map": {**node["map"], "version": 0}}, "map.version"),
        ("node", {**node, "place_gate": "0.42"}, "place_gate"),
        ("node", {**node, "privacy": {"stores_images": True, "retention_days": 0}}, "stores_images must be true"),
        ("node", {**node, "registration": {**registrar, "register": -1}}, "registration.register"),
        ("node", {**node, "registration": {**registrar, "token": "secret"}}, "registration.token"),
        ("node", {**node, "admission": {**admission, "refused": {"wait": "0"}}}, "admission.refused.wait"),
        ("node", {**node, "admission": {**admission, "wait_s": -1.0}}, "admission.wait_s"),
        ("node", {**node, "debug": True}, "debug"),
        ("registry", {**registry, "publication": {**publication, "role": "leader"}}, "publication.role"),
        ("registry", {**registry, "publication": {**publication, "published": True}}, "publication.published"),
        ("registry", {**registry, "publication": {**publication, "skipped": [{"service_id": "far"}]}},
         "publication.skipped.0.reason"),
        ("registry", {**registry, "publication": {**publication, "dns": {**dns, "signed": "no"}}},
         "publication.dns.signed"),
        ("registry", {**registry, "publication": {**publication, "dns": {**dns, "keys": []}}}, "publication.dns.keys"),
        ("registry", {**registry, "services_live": -1}, "services_live"),
        ("registry", {k: v for k, v in registry.items() if k != "organizations"}, "organizations"),
    ]
    texts: Cases = [
        ("node", _nan(node, ["place_gate"]), "place_gate"),
        ("node", _nan(node, ["admission", "wait_s"], "Infinity"), "admission.wait_s"),
    ]
    valid = [("node", node), ("node", alone), ("registry", registry), ("registry", standby),
             ("registry", {**registry, "publication": {k: v for k, v in publication.items() if k != "dns"}})]
    return {"description": "GET /health of the node (kind node) and the registry (kind registry), protocol section "
            "22: accepted as they are (publication.dns only with a publisher's report), refused naming the field; "
            "invalid_text: JSON texts with NaN or Infinity, refused",
            **_cases({"node": NodeHealth, "registry": RegistryHealth}, valid, invalid, texts)}  # fmt: skip


def waypoint_write_vectors() -> dict:
    from openflame.protocol.waypoints import WaypointDeleted, WaypointWritten

    wp = {"id": "wp-af2f728aebe0", "name": "Fire exit", "tags": ["exit", "safety"], "description": "",
          "position": {"x": 1.0, "y": 2.0, "z": 0.5}, "created": "2026-12-24T03:00:00.000000Z",
          "updated": "2026-12-24T03:00:00.000000Z"}  # fmt: skip
    door = {**wp, "id": "wp-1c647c0e2e84", "name": "Door", "kind": "door", "description": "the east door"}
    written = {"waypoint": wp, "revision": 1}
    invalid: Cases = [
        ("written", {"waypoint": wp}, "revision"),
        ("written", {**written, "revision": 0}, "revision"),
        ("written", {**written, "revision": "1"}, "revision"),
        ("written", {**written, "etag": '"r1"'}, "etag"),
        ("written", {**written, "waypoint": {**wp, "id": "../x"}}, "waypoint.id"),
        ("written", {**written, "waypoint": {**wp, "name": "n" * 81}}, "waypoint.name"),
        ("written", {**written, "waypoint": {**wp, "kind": "window"}}, "waypoint.kind"),
        ("written", {**written, "waypoint": {k: v for k, v in wp.items() if k != "position"}}, "waypoint.position"),
        ("deleted", {"deleted": "wp-af2f728aebe0"}, "revision"),
        ("deleted", {"deleted": "wp/../../x", "revision": 4}, "deleted"),
        ("deleted", {"deleted": "d" * 65, "revision": 4}, "deleted"),
        ("deleted", {"deleted": 7, "revision": 4}, "deleted"),
    ]
    texts: Cases = [("written", _nan(written, ["waypoint", "position", "x"]), "waypoint.position.x")]
    valid = [("written", written), ("written", {"waypoint": door, "revision": 12}),
             ("deleted", {"deleted": "wp-af2f728aebe0", "revision": 4})]  # fmt: skip
    return {"description": "the answers of the waypoint writes, protocol section 18: POST and PUT /v1/waypoints "
            "(kind written), DELETE /v1/waypoints/{id} (kind deleted): accepted as they are, refused naming the "
            "field; invalid_text: JSON texts with NaN, refused",
            **_cases({"written": WaypointWritten, "deleted": WaypointDeleted}, valid, invalid, texts)}  # fmt: skip


def build_bodies() -> dict[str, dict]:
    return {
        "scan_bodies.json": scan_vectors(),
        "georegistration_bodies.json": georegistration_vectors(),
        "health_bodies.json": health_vectors(),
        "waypoint_writes.json": waypoint_write_vectors(),
    }
