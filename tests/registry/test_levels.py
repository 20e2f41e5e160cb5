"""Buildings and levels in the registry (docs/registry.md "Buildings and levels"), on
both backends: one organization's services in one building may not claim the same altitude
(409 naming the other service and both ranges), their ordinals go up with altitude, they share
one datum; another organization may overlap (a different tenant); an update of the service itself,
or a range freed by a deregistration, is accepted; the explorer's answer carries the building and
levels, and the org command line takes them as flags."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import select

from openflame.registry.models import Service
from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec

BUILDING = {"id": "ghc", "name": "Gates Hall", "osm": "way/123"}


def level(name: str, ordinal: int, lo: float, hi: float, datum: str = "wgs84-ellipsoid") -> dict[str, Any]:
    return {"name": name, "ordinal": ordinal, "altitude": {"min_m": lo, "max_m": hi, "datum": datum}}


def with_levels(sid: str, domain: str, levels: list[dict[str, Any]] | None, building=BUILDING) -> dict[str, Any]:
    body = spec(sid, domain)
    cov = {"geometry": body["coverage"]["geometry"]}
    if building is not None:
        cov["building"] = building
    if levels is not None:
        cov["levels"] = levels
    body["coverage"] = cov
    return body


@pytest.fixture
def orgs(client, store, dns_server):
    adm = admin(store)
    out = {}
    for slug, domain in (("org-a", "a.example.org"), ("org-b", "b.example.org")):
        h = make_org(client, adm, slug)
        prove_domain_dns(client, h, dns_server, domain)
        out[slug] = (h, domain, enroll(client, h).public_key.keyid)
    return out


def put(client, org, sid: str, levels, building=BUILDING):
    h, domain, keyid = org
    return client.put(f"/v1/org/services/{sid}", json=with_levels(sid, domain, levels, building), headers=h,
                      params={"node_keyid": keyid})  # fmt: skip


def test_overlap_within_one_organization_is_refused_naming_the_other_service(client, store, orgs):
    a, b = orgs["org-a"], orgs["org-b"]
    assert put(client, a, "lab", [level("Ground", 0, 280.0, 283.0)]).status_code == 200
    # The next floor up starts where the ground floor ends: touching is not overlapping.
    assert put(client, a, "office", [level("First", 1, 283.0, 286.0)]).status_code == 200
    r = put(client, a, "annex", [level("First", 1, 284.0, 287.0)])
    assert r.status_code == 409, r.text
    err = r.json()
    assert err["error"] == "level_overlap"
    assert "'office'" in err["message"] and "'ghc'" in err["message"], err
    assert "284 to 287 m" in err["message"] and "283 to 286 m" in err["message"], err
    # A different organization is a different tenant: the same altitude is its own.
    assert put(client, b, "cafe", [level("Ground", 0, 280.0, 283.0)]).status_code == 200
    # The same organization in another building: no conflict.
    assert put(client, a, "annex", [level("First", 1, 284.0, 287.0)], {"id": "ghc-annex"}).status_code == 200
    # An update of the service itself is never its own conflict.
    assert put(client, a, "office", [level("First", 1, 283.5, 286.5)]).status_code == 200
    with store._read() as s:
        rows = dict(s.execute(select(Service.service_id, Service.building_id)).all())
    assert rows == {"lab": "ghc", "office": "ghc", "cafe": "ghc", "annex": "ghc-annex"}


def test_a_deregistered_service_frees_its_range(client, orgs):
    a = orgs["org-a"]
    assert put(client, a, "office", [level("First", 1, 283.0, 286.0)]).status_code == 200
    assert put(client, a, "office-2", [level("First", 1, 283.0, 286.0)]).status_code == 409
    assert client.delete("/v1/org/services/office", headers=a[0]).status_code == 204
    assert put(client, a, "office-2", [level("First", 1, 283.0, 286.0)]).status_code == 200


def test_ordinals_go_up_with_altitude_and_one_datum(client, orgs):
    a = orgs["org-a"]
    assert put(client, a, "lab", [level("Ground", 0, 280.0, 283.0)]).status_code == 200
    # Ordinal 2 below the ground floor's altitude: the ordinals contradict the altitudes.
    r = put(client, a, "attic", [level("Second", 2, 270.0, 273.0)])
    assert r.status_code == 409 and r.json()["error"] == "level_order", r.text
    assert "'lab'" in r.json()["message"], r.text
    # The same ordinal as another service's level, at another altitude.
    r = put(client, a, "lab-2", [level("Ground bis", 0, 290.0, 293.0)])
    assert r.status_code == 409 and r.json()["error"] == "level_order", r.text
    r = put(client, a, "geoid", [level("First", 1, 250.0, 253.0, "egm96-geoid")])
    assert r.status_code == 409 and r.json()["error"] == "level_datum", r.text
    assert "egm96-geoid" in r.json()["message"] and "wgs84-ellipsoid" in r.json()["message"]
    # Right order, right datum: accepted; a service may cover two levels.
    two = [level("First", 1, 283.0, 286.0), level("Second", 2, 286.0, 289.0)]
    assert put(client, a, "stairs", two).status_code == 200


def test_one_services_own_levels_are_checked(client, orgs):
    a = orgs["org-a"]
    for levels in (
        [level("One", 1, 283.0, 286.0), level("Ground", 0, 280.0, 283.0)],  # ordinals descending
        [level("Ground", 0, 280.0, 284.0), level("One", 1, 283.0, 286.0)],  # overlapping
        [level("Ground", 0, 280.0, 283.0), level("Ground again", 0, 283.0, 286.0)],  # same ordinal
    ):
        r = put(client, a, "bad", levels)
        assert r.status_code == 422, r.text
        assert "ordinal" in r.json()["message"] or "overlap" in r.json()["message"], r.text
    r = put(client, a, "bad", [level("Ground", 0, 280.0, 283.0)], building=None)
    assert r.status_code == 422 and "building" in r.json()["message"], r.text


def test_the_explorer_answer_carries_building_and_levels(client, orgs):
    a = orgs["org-a"]
    assert put(client, a, "lab", [level("Ground", 0, 280.0, 283.0)]).status_code == 200
    assert put(client, a, "park", None, building=None).status_code == 200
    got = {s["service_id"]: s for s in client.get("/v1/explorer/services").json()["services"]}
    assert got["lab"]["building"] == BUILDING
    assert got["lab"]["levels"] == [level("Ground", 0, 280.0, 283.0)]
    assert got["park"]["building"] is None and got["park"]["levels"] is None
    manifest = client.get("/v1/manifests/lab").json()["signed"]
    assert manifest["coverage"]["levels"] == got["lab"]["levels"]


def test_migration_0004_keeps_existing_services(settings):
    """A registry of before levels (schema 0003) with a service upgrades in place: the row stays,
    its building id is NULL (no building) until it registers again."""
    from alembic import command
    from alembic.config import Config
    from sqlalchemy import inspect, text

    from openflame.registry.db import MIGRATIONS, make_engine, migrate

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.db_url)
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as conn:
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "0003")
        assert "building_id" not in {c["name"] for c in inspect(conn).get_columns("services")}
        conn.execute(text("INSERT INTO organizations (id, slug, name, created_at) VALUES (1, 'old', 'Old', 0)"))
        conn.execute(text(
            "INSERT INTO services (id, service_id, org_id, spec_json, host, port, min_lon, min_lat, max_lon, "
            "max_lat, area_m2, precision_used, version, lease_expires_at, created_at, updated_at) VALUES "
            "(1, 'old-svc', 1, '{}', 'h.example', 443, 0, 0, 1, 1, 1, 8, 3, 0, 0, 0)"
        ))  # fmt: skip
    migrate(engine)
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT service_id, version, building_id FROM services")).all()
        assert rows == [("old-svc", 3, None)]
        assert "ix_services_org_building" in {i["name"] for i in inspect(conn).get_indexes("services")}
    engine.dispose()
