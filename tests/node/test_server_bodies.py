"""The servers' other answers from real servers (docs/protocol.md §18, §20-§22): the scan API,
the geo-registration answer, the waypoint writes and ``/health`` of the node and of the registry
are openflame.protocol's models, written back unchanged by them (a scan job with only its
state's keys), and the OpenAPI documents name them. (The shared vectors:
tests/protocol/test_server_body_vectors.py; what the routes do: test_scan.py, test_georegister.py,
test_waypoints.py.)"""

from __future__ import annotations

import json
import time
from pathlib import Path

from fastapi.testclient import TestClient

from openflame.node.config import NodeSettings
from openflame.node.server import create_app
from openflame.protocol.georegistration import GeoRegistration
from openflame.protocol.health import NodeHealth, RegistryHealth
from openflame.protocol.scans import FrameStored, GpsStored, ScanJob, ScanStatus
from openflame.protocol.waypoints import WaypointDeleted, WaypointWritten
from openflame.testbed import living

from . import capture_apps as ca
from .helpers import ISSUER, KEY, WP, StubLocalizer, bearer, frame_header, jpeg, lab_geo, lab_points


def _named(doc: dict, path: str, method: str, status: str = "200") -> str:
    ok = doc["paths"][path][method]["responses"][status]
    return ok["content"]["application/json"]["schema"]["$ref"].rsplit("/")[-1]


def _same(model, body: dict, exclude_unset: bool = False) -> None:
    assert model.model_validate(body).model_dump(mode="json", exclude_unset=exclude_unset) == body


def test_scan_and_waypoint_answers_are_their_models(tmp_path: Path):
    s = NodeSettings(service_id="lab", web={"enabled": False}, access={"issuer_keys": [KEY.public_key.public_hex],
                     "issuer": ISSUER}, scan={"dir": str(tmp_path / "scans"), "conf": "sift"})  # fmt: skip
    shot = ca.shots(ca.path_poses(1))[0]
    with TestClient(create_app(s, localizer=StubLocalizer(tmp_path / "map"))) as c:  # type: ignore[arg-type]
        created = c.post("/v1/scans", headers=bearer())
        assert created.status_code == 201
        sid = created.json()["id"]
        assert created.json()["job"] == {"state": "recording"}  # a job's keys are its state's
        stored = c.put(f"/v1/scans/{sid}/frames/0", content=jpeg(shot.image), headers={**bearer(),
                       "Content-Type": "image/jpeg", "X-OpenFLAME-Frame": frame_header(shot.T_B_C)})  # fmt: skip
        fixes = {"fixes": [{"t": 1.0, "lat": 40.4, "lon": -79.9, "accuracy_m": 5.0}]}
        gps = c.put(f"/v1/scans/{sid}/gps", json=fixes, headers=bearer())
        nan = c.put(f"/v1/scans/{sid}/gps", content=json.dumps(fixes).replace("1.0", "NaN"), headers=bearer())
        status = c.get(f"/v1/scans/{sid}", headers=bearer())
        too_few = c.post(f"/v1/scans/{sid}/build", headers=bearer())
        written = c.post("/v1/waypoints", json=WP, headers=bearer())
        deleted = c.delete(f"/v1/waypoints/{written.json()['waypoint']['id']}", headers=bearer())
        doc = c.get("/openapi.json").json()
    _same(ScanStatus, created.json(), exclude_unset=True)
    _same(FrameStored, stored.json())
    _same(GpsStored, gps.json())
    _same(ScanStatus, status.json(), exclude_unset=True)
    assert status.headers["cache-control"] == "no-store" and status.json()["frames"] == [0]
    assert gps.json() == {"gps_fixes": 1} and stored.json()["index"] == 0
    assert nan.status_code == 422 and "fixes.0.t" in nan.text  # NaN is not JSON: refused, not stored
    assert too_few.status_code == 409
    _same(WaypointWritten, written.json())
    _same(WaypointDeleted, deleted.json())
    assert written.status_code == 201 and written.headers["etag"] == '"r1"' and deleted.headers["etag"] == '"r2"'
    assert _named(doc, "/v1/scans", "post", "201") == "ScanStatus"
    assert _named(doc, "/v1/scans/{scan_id}", "get") == "ScanStatus"
    assert _named(doc, "/v1/scans/{scan_id}/frames/{index}", "put") == "FrameStored"
    assert _named(doc, "/v1/scans/{scan_id}/gps", "put") == "GpsStored"
    assert _named(doc, "/v1/scans/{scan_id}/build", "post", "202") == "ScanJob"
    assert _named(doc, "/v1/waypoints", "get") == "WaypointDocument"
    assert _named(doc, "/v1/waypoints", "post", "201") == "WaypointWritten"
    assert _named(doc, "/v1/waypoints/{waypoint_id}", "put") == "WaypointWritten"
    assert _named(doc, "/v1/waypoints/{waypoint_id}", "delete") == "WaypointDeleted"
    assert ScanJob.model_fields.keys() >= {"state", "stage", "error"}


def test_georegistration_and_node_health_are_their_models(tmp_path: Path):
    lab = living.copy_map(living.base_map(), tmp_path / "lab")
    B, M = lab_points()
    cps = [{"map": list(map(float, p)), "lat": g[0], "lon": g[1], "h": g[2]}
           for p, g in zip(M[:4], [lab_geo(p) for p in B[:4]], strict=True)]  # fmt: skip
    s = NodeSettings(map=lab, service_id="lab", web={"enabled": False}, map_watch_s=0,
                     access={"issuer_keys": [KEY.public_key.public_hex], "issuer": ISSUER})  # fmt: skip
    with TestClient(create_app(s)) as c:
        dry = c.post("/v1/map/georegistration", json={"control_points": cps, "dry_run": True}, headers=bearer())
        anchor = dry.json()["anchor"]
        placed = json.dumps({"anchor": anchor, "accuracy_m": 0.5})
        nan = placed.replace(json.dumps(anchor["position"]["h"]), "NaN")  # not JSON; Python's reader took it
        assert nan != placed
        bad = c.post("/v1/map/georegistration", content=nan, headers=bearer())
        health = c.get("/health")
        doc = c.get("/openapi.json").json()
    assert dry.status_code == 200 and health.status_code == 200
    _same(GeoRegistration, dry.json())
    _same(NodeHealth, health.json())
    assert dry.json()["version"] is None and len(dry.json()["residuals_m"]) == 4
    assert health.json()["map"]["version"] == 1 and health.json()["map"]["frame_id"] == "lab-scan"
    assert bad.status_code == 422 and "not finite" in bad.text  # nothing saved: the version is still 1
    assert _named(doc, "/v1/map/georegistration", "post") == "GeoRegistration"
    assert _named(doc, "/health", "get") == "NodeHealth"


def test_registry_health_is_its_model_with_and_without_the_dns_report(tmp_path: Path):
    from openflame.registry.api import create_app as registry_app
    from openflame.registry.db import migrate
    from openflame.registry.settings import RegistrySettings
    from openflame.registry.store import RegistryStore

    apex = "vps.test.openflame.example"
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": apex, "nameservers": [{"name": f"ns1.{apex}", "addresses": ["127.0.0.1"]}]}))
    for dns in (False, True):
        kw = {"publisher": "dns", "publisher_options": {"zone_dir": str(tmp_path / "zones"), "config": str(cfg)}}
        rs = RegistrySettings(data_dir=tmp_path / f"registry-{dns}", apex=apex, public_url="http://r.example",
                              debounce_seconds=0.02, sweep_seconds=0.2, **(kw if dns else {}))  # fmt: skip
        store = RegistryStore(rs)
        migrate(store.engine)
        with TestClient(registry_app(rs, store)) as c:
            deadline = time.monotonic() + 30
            while not (body := c.get("/health").json())["publication"]["published"]:
                assert time.monotonic() < deadline, "the registry never published"
                time.sleep(0.05)
            doc = c.get("/openapi.json").json()
        store.close()
        _same(RegistryHealth, body, exclude_unset=True)
        assert ("dns" in body["publication"]) is dns
        if dns:
            assert body["publication"]["dns"]["zones"] > 0 and body["publication"]["dns"]["signed"] is False
        assert _named(doc, "/health", "get") == "RegistryHealth"


def test_a_publisher_plugin_reporting_another_shape_leaves_health_answering(tmp_path: Path):
    """A publisher plug-in's ``status()`` is its own code: one that reports another shape, or
    raises, is left out of ``publication.dns`` (and logged) instead of turning /health into a 500."""
    from openflame.registry.publication import PublicationWorker
    from openflame.registry.settings import RegistrySettings
    from openflame.registry.store import RegistryStore

    class Odd:
        def __init__(self, report):
            self.report = report

        def publish(self, snapshot) -> None:
            pass

        def status(self):
            return self.report()

    def boom():
        raise RuntimeError("the plug-in fell over")

    rs = RegistrySettings(data_dir=tmp_path / "registry", apex="vps.test.openflame.example", public_url="http://r")
    store = RegistryStore(rs)
    good = {"zones": 3, "services": 1, "cursor": 2, "skipped": [], "legacy_pending": False, "signed": False}
    try:
        for report, kept in ((lambda: good, True), (lambda: {**good, "zone_bytes": 10}, False),
                             (lambda: {"zones": "many"}, False), (boom, False)):  # fmt: skip
            status = PublicationWorker(store, Odd(report), rs).status()
            assert ("dns" in status) is kept, status
            RegistryHealth.model_validate({"status": "ok", "publication": status, "organizations": 0,
                                           "services_live": 0})  # fmt: skip
        assert status["skipped"] == []
    finally:
        store.close()
