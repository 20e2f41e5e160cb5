"""The registry hands the DNS part the changes since its last publication (both backends): every
write that changes what DNS shows of a service is in the next change set, nothing else is, and
applied on top of a snapshot they always equal a fresh snapshot."""

from __future__ import annotations

import time

import pytest

from openflame.protocol.publication import PublishedChanges, PublishedSet
from openflame.registry.publication import LeaseLost, PublisherLease
from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec


def _apply(state: dict, changes: PublishedChanges) -> dict:
    state = dict(state)
    for sid in changes.removed:
        state.pop(sid, None)
    for svc in changes.upserts:
        state[svc.instance.service_id] = svc
    return state


def _as_dict(snapshot: PublishedSet) -> dict:
    return {s.instance.service_id: s for s in snapshot.services}


def test_change_sets_carry_exactly_the_dns_visible_changes(client, store, settings, dns_server, clock):
    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cs.cmu.edu")
    key = enroll(client, h)

    def put(sid: str, **kw) -> None:
        r = client.put(f"/v1/org/services/{sid}", json=spec(sid, "cs.cmu.edu", **kw), headers=h,
                       params={"node_keyid": key.keyid})  # fmt: skip
        assert r.status_code == 200, r.text

    put("lab-a")
    put("lab-b", lon=-79.94)
    base = store.published_snapshot()
    state, cursor, as_of = _as_dict(base.snapshot), base.cursor, base.as_of

    def step():
        nonlocal state, cursor, as_of
        p = store.published_changes(cursor, as_of)
        assert p.changes.since == cursor and p.cursor >= cursor
        # A removal of what is not published is a no-op (a lapsed service re-signed, say): count
        # only those that take something out of DNS.
        removed = set(p.changes.removed) & state.keys()
        state, cursor, as_of = _apply(state, p.changes), p.cursor, p.as_of
        assert state == _as_dict(store.published_snapshot().snapshot)  # change sets add up to the truth
        return {s.instance.service_id for s in p.changes.upserts}, removed

    assert step() == (set(), set())  # nothing happened
    clock.advance(5)
    assert client.post("/v1/org/services/lab-a/renew", headers=h).status_code == 200
    assert step() == (set(), set())  # a renewal of a live service changes nothing DNS shows
    put("lab-a", size_m=9)  # a new covering and manifest
    assert step() == ({"lab-a"}, set())
    clock.advance(settings.lease_seconds + 1)  # both leases lapse (lab-a's was renewed 5 s later)
    assert step() == (set(), {"lab-a", "lab-b"})
    assert client.post("/v1/org/services/lab-b/renew", headers=h).status_code == 200  # back from a lapse
    assert step() == ({"lab-b"}, set())
    assert client.delete("/v1/org/services/lab-b", headers=h).status_code == 204
    assert step() == (set(), {"lab-b"})
    put("lab-c")
    assert step() == ({"lab-c"}, set())
    store.refresh_manifests(all_services=True)  # re-signed: a new digest in TXT
    assert step() == ({"lab-c"}, set())
    assert client.delete(f"/v1/org/node-keys/{key.keyid}", headers=h).status_code == 204
    assert step() == (set(), {"lab-c"})  # unsigned with its revoked key: out of DNS


def test_one_publisher_lease_per_data_directory(settings, store):
    """On SQLite the lease is a lock file: a second process (here a second lease) stays standby
    until the first lets go, as a killed process does."""
    first, second = PublisherLease(store, settings), PublisherLease(store, settings)
    assert first.try_acquire()
    assert not second.try_acquire()
    first.check()
    first.release()
    assert second.try_acquire()
    second.check()
    second.release()


@pytest.mark.parametrize("backend", ["postgis"])  # the SQLite lease is a lock file: no session to time out
def test_a_long_publication_keeps_the_lease_and_a_stuck_one_loses_it(backend, settings, store):
    """On PostGIS the lease's session ends after ``publisher_lease_seconds`` idle (that is how a hung
    publisher loses it). A publication that runs longer than a lease without checking the lease (a
    first one at 100k signed services) keeps it: the heartbeat keeps the session busy. A publication
    thread that has not checked the lease for the busy limit is taken for stuck and loses it."""
    settings = settings.model_copy(update={"publisher_lease_seconds": 1.0})
    busy, standby = PublisherLease(store, settings), PublisherLease(store, settings)
    assert busy.try_acquire()
    time.sleep(3.5)  # "publishing": no check() for three and a half leases
    busy.check()  # still held: the heartbeat kept the session from timing out
    assert not standby.try_acquire()
    busy.busy_limit = 0.5  # from now on, a check more than half a second ago means stuck
    time.sleep(3.5)
    with pytest.raises(LeaseLost):
        busy.check()
    assert standby.try_acquire()  # the server ended the stuck holder's session, and its lock
    standby.release()
    busy.release()


def test_a_service_with_levels_is_published_with_its_level_hint(client, store, dns_server):
    """The published instance carries the DNS level hint of the registered coverage (protocol
    1.3, section 6.1); one without levels carries none; new levels are a DNS-visible change."""
    from openflame.protocol import dnssd

    h = make_org(client, admin(store), "cmu")
    prove_domain_dns(client, h, dns_server, "cs.cmu.edu")
    key = enroll(client, h)

    def level(ordinal: int) -> dict:
        lo = 280.0 + 3.5 * ordinal
        return {"name": f"L{ordinal}", "ordinal": ordinal, "altitude": {"min_m": lo, "max_m": lo + 3.5}}

    def put(sid: str, levels: list[dict] | None) -> None:
        body = spec(sid, "cs.cmu.edu")
        if levels:
            body["coverage"] = {**body["coverage"], "building": {"id": "cmu-gates"}, "levels": levels}
        r = client.put(f"/v1/org/services/{sid}", json=body, headers=h, params={"node_keyid": key.keyid})
        assert r.status_code == 200, r.text

    put("gates-ground", [level(0)])
    put("gates-plain", None)
    snap = store.published_snapshot()
    got = {s.instance.service_id: s.instance.level_hint for s in snap.snapshot.services}
    assert got["gates-ground"] == dnssd.LevelHint(280.0, 283.5, "wgs84-ellipsoid", "cmu-gates", 0, 0)
    assert got["gates-plain"] is None
    ground = next(s.instance for s in snap.snapshot.services if s.instance.service_id == "gates-ground")
    txt = next(d for _n, _ttl, t, d in dnssd.records_for_service(ground, ["dppn"], "x.example") if t == "TXT")
    assert '"alt=280.0:283.5" "lvl=0:0@cmu-gates"' in txt
    put("gates-ground", [level(0), level(1)])
    p = store.published_changes(snap.cursor, snap.as_of)
    assert [s.instance.level_hint.txt_strings() for s in p.changes.upserts] == [
        ["alt=280.0:287.0", "lvl=0:1@cmu-gates"]
    ]
