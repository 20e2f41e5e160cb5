"""Zone rendering, settings, keys, Corefile and the CLI, without a running CoreDNS."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import re
import shutil
import subprocess
from pathlib import Path

import dns.dnssec
import dns.name
import dns.rdataclass
import dns.rdatatype
import dns.zone
import pytest
from typer.testing import CliRunner

from openflame.cli.main import app
from openflame.dns.coredns import CorefileOptions, render_corefile, served_origins
from openflame.dns.keys import KeyFileError, find_keys, generate_key, load_key
from openflame.dns.settings import SettingsError, load_settings
from openflame.dns.signer import expand_lines
from openflame.dns.zones import (
    RESTART_STATE_FILE,
    StaleChanges,
    ZonePublisher,
    legacy_instance_zone,
    publisher_from_registry,
    shard_origin,
    zone_file_name,
)
from openflame.protocol import geocell
from openflame.protocol.dnssd import NEGATIVE_TTL, browse_name, instance_name, instance_shard, legacy_instance_name
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

from .conftest import APEX, make_settings
from .helpers import service


def _load(zone_dir: Path, origin: str) -> dns.zone.Zone:
    return dns.zone.from_file(str(zone_dir / zone_file_name(origin)), origin=origin + ".", relativize=False)


def test_layout_every_zone_parses_and_holds_what_it_should(tmp_path: Path):
    pub = ZonePublisher(tmp_path, make_settings())
    svc = service("lab-a")
    pub.publish(PublishedSet(APEX, 1, (svc,)))
    origins = pub.origins()
    # apex, 1 024 two-character shards less the 32 under the delegated "9", the version-1 zone
    assert len(origins) == 1 + 1024 - 32 + 1
    assert shard_origin("9q", APEX) not in origins and shard_origin("dr", APEX) in origins
    assert set(served_origins(tmp_path)) == set(origins)
    for origin in origins:
        z = _load(tmp_path, origin)
        soa = z.find_rdataset(origin + ".", "SOA")[0]
        assert soa.minimum == NEGATIVE_TTL
    shard = _load(tmp_path, shard_origin(svc.cells[0][:2], APEX))
    for cell in svc.cells:
        targets = {r.target.to_text() for r in shard.find_rdataset(browse_name(cell, APEX) + ".", "PTR")}
        assert targets == {instance_name("lab-a", APEX) + ".", legacy_instance_name("lab-a", APEX) + "."}
    home = _load(tmp_path, shard_origin(instance_shard("lab-a"), APEX))
    assert home.find_rdataset(instance_name("lab-a", APEX) + ".", "SRV")[0].port == 443
    legacy = _load(tmp_path, legacy_instance_zone(APEX))
    assert b"txtvers=1" in legacy.find_rdataset(legacy_instance_name("lab-a", APEX) + ".", "TXT")[0].strings
    apex = _load(tmp_path, APEX)
    # The apex delegates to each child zone it serves itself, and to the other registry for "9".
    assert apex.find_rdataset(shard_origin("dr", APEX) + ".", "NS")
    assert apex.find_rdataset(legacy_instance_zone(APEX) + ".", "NS")
    assert {r.target.to_text() for r in apex.find_rdataset(f"9.{APEX}.", "NS")} == {f"ns-9.{APEX}."}
    assert apex.find_rdataset(f"ns-9.{APEX}.", "A")[0].address == "192.0.2.9"
    assert apex.find_rdataset(f"ns1.{APEX}.", "A")[0].address == "127.0.0.1"
    # The campus delegation (dr5x) sits in its shard.
    campus = _load(tmp_path, shard_origin("dr", APEX))
    assert campus.find_rdataset(geocell.cell_to_name("dr5x", APEX) + ".", "NS")


@pytest.mark.parametrize(("chars", "zones"), [(1, 1 + 31 + 1), (2, 1 + 1024 - 32 + 1), (3, 1 + 32768 - 1024 + 1)])
def test_shard_length_sets_the_zone_count(tmp_path: Path, chars: int, zones: int):
    pub = ZonePublisher(tmp_path, make_settings(shard_chars=chars, delegations=[make_settings().delegations[1]]))
    assert len(pub.origins()) == zones
    svc = service("lab-a")
    e = pub._entry(svc)
    assert e.target == instance_name("lab-a", APEX, instance_shard("lab-a", chars))
    assert set(e.ptr_cells) == {shard_origin(svc.cells[0][:chars], APEX)}


def test_instance_shard_is_the_protocols_and_skips_delegated_prefixes(tmp_path: Path):
    pub = ZonePublisher(tmp_path, make_settings(delegations=[]))
    ids = [f"svc-{i}" for i in range(3000)] + ["a", "z" * 63, "0-0"]
    assert all(pub.instance_shard(sid) == instance_shard(sid) for sid in ids)
    # With "9" delegated away, ids whose first shard starts with 9 go to their next attempt.
    pub9 = ZonePublisher(tmp_path, make_settings())
    moved = [sid for sid in ids if instance_shard(sid).startswith("9")]
    assert moved
    for sid in moved:
        got = pub9.instance_shard(sid)
        assert not got.startswith("9") and got == next(
            instance_shard(sid, 2, a) for a in range(1, 64) if not instance_shard(sid, 2, a).startswith("9")
        )


def _written(result) -> set[str]:
    return set(result.written)


def test_one_changed_service_rewrites_only_the_zones_it_touches(tmp_path: Path):
    """A change of one service rewrites the small zones it touches and nothing else; the
    version-1 zone follows at most every legacy_interval seconds (maintain() writes it)."""
    now = [1_800_000_000.0]
    pub = ZonePublisher(tmp_path, make_settings(legacy_interval=30), clock=lambda: now[0])
    rng = random.Random(1)
    places = [(40.44, -79.94), (-33.86, 151.2), (48.85, 2.35), (37.77, -122.42), (35.68, 139.69)]
    svcs = {f"s{i}": service(f"s{i}", *rng.choice(places)) for i in range(40)}
    first = pub.publish(PublishedSet(APEX, 1, tuple(svcs.values()), cursor=10))
    assert len(first.written) == len(pub.origins()) and legacy_instance_zone(APEX) in first.written
    home = shard_origin(instance_shard("s3"), APEX)
    ptr = {shard_origin(c[:2], APEX) for c in svcs["s3"].cells}
    assert home not in ptr  # the test wants the two apart

    gen = [1]

    def change(upserts=(), removed=()):
        gen[0] += 1
        now[0] += 1
        return pub.apply_changes(
            PublishedChanges(APEX, gen[0], pub.cursor, pub.cursor + 1, tuple(upserts), tuple(removed))
        )

    # A new manifest (TXT only): the instance's shard, one file of a few kilobytes.
    old = svcs["s3"]
    new_manifest = dataclasses.replace(old.instance, manifest_sha256="ef" * 32, manifest_version=2)
    r = change([PublishedService(new_manifest, old.cells)])
    assert _written(r) == {home} and r.legacy_pending and r.bytes_written < 10_000
    # A move to another continent: the old and the new PTR shard and the instance's shard.
    moved = service("s3", -33.0, 151.0, version=3)
    r = change([moved])
    assert _written(r) == {home} | ptr | {shard_origin(c[:2], APEX) for c in moved.cells}
    # Removal: the same zones as it had.
    r = change(removed=["s3"])
    assert _written(r) == {home} | {shard_origin(c[:2], APEX) for c in moved.cells}
    # An unchanged service handed over again: nothing.
    assert change([svcs["s5"]]).written == ()
    # The version-1 zone waited; after legacy_interval, maintain() writes it (and only it).
    assert pub.maintain() is None
    now[0] += 30
    r = pub.maintain()
    assert r is not None and _written(r) == {legacy_instance_zone(APEX)} and not r.legacy_pending
    legacy = _load(tmp_path, legacy_instance_zone(APEX))
    assert legacy.get_rdataset(legacy_instance_name("s3", APEX) + ".", "SRV") is None
    # A change set that does not start where the publisher stands is refused.
    with pytest.raises(StaleChanges):
        pub.apply_changes(PublishedChanges(APEX, 99, pub.cursor - 1, pub.cursor + 5, (svcs["s1"],)))


def test_version_1_ptrs_wait_for_their_instance_records(tmp_path: Path):
    """A new service's version-1 PTR appears only once the version-1 zone holds its SRV/TXT."""
    now = [1_800_000_000.0]
    pub = ZonePublisher(tmp_path, make_settings(legacy_interval=30), clock=lambda: now[0])
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"),), cursor=1))
    now[0] += 1
    new = service("lab-b", lat=-33.86, lon=151.2)
    pub.apply_changes(PublishedChanges(APEX, 2, 1, 2, (new,)))
    z = _load(tmp_path, shard_origin(new.cells[0][:2], APEX))
    assert {r.target.to_text() for r in z.find_rdataset(browse_name(new.cells[0], APEX) + ".", "PTR")} == {
        instance_name("lab-b", APEX) + "."
    }
    now[0] += 30
    r = pub.maintain()
    assert legacy_instance_zone(APEX) in r.written and shard_origin(new.cells[0][:2], APEX) in r.written
    assert r.written.index(legacy_instance_zone(APEX)) == 0  # the instance records first
    z = _load(tmp_path, shard_origin(new.cells[0][:2], APEX))
    assert len(z.find_rdataset(browse_name(new.cells[0], APEX) + ".", "PTR")) == 2


def test_a_change_that_finds_the_version_1_zone_due_is_written_before_it(tmp_path: Path, monkeypatch):
    """Change to answer: when a change arrives after legacy_interval, its own zones
    are renamed into place before the version-1 zone is rendered and written, so the version-2
    answer does not wait for that zone (29 MB at 100k services). At every rename, every PTR of the
    file put in place points at a name that some file on disk already holds (version 1 or 2)."""
    import openflame.dns.zones as zones_mod

    now = [1_800_000_000.0]
    pub = ZonePublisher(tmp_path, make_settings(legacy_interval=30), clock=lambda: now[0])
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"),), cursor=1))
    renamed: list[str] = []
    real = zones_mod.replace_file

    def checked(src: str, dst: Path) -> None:
        origin = dst.name[3:]
        z = dns.zone.from_file(src, origin=origin + ".", relativize=False)
        for name, rds in z.iterate_rdatasets("PTR"):
            for rd in rds:
                target = rd.target.to_text().rstrip(".")
                holder = pub.zone_of(target)
                if holder == origin:
                    continue
                there = _load(tmp_path, holder)
                assert there.get_rdataset(target + ".", "SRV") is not None, f"{origin}: {name} -> {target}, not written"
        real(src, dst)
        renamed.append(origin)

    monkeypatch.setattr(zones_mod, "replace_file", checked)
    now[0] += 31  # the version-1 zone is due
    new = service("lab-b", lat=-33.86, lon=151.2)
    home, ptr = shard_origin(instance_shard("lab-b"), APEX), shard_origin(new.cells[0][:2], APEX)
    r = pub.apply_changes(PublishedChanges(APEX, 2, 1, 2, (new,)))
    legacy = legacy_instance_zone(APEX)
    assert set(r.written) == {home, ptr, legacy} and not r.legacy_pending
    # home and ptr first (the change), then the version-1 zone, then ptr again with its version-1 PTR
    assert renamed == [home, ptr, legacy, ptr], renamed
    z = _load(tmp_path, ptr)
    assert {x.target.to_text() for x in z.find_rdataset(browse_name(new.cells[0], APEX) + ".", "PTR")} == {
        instance_name("lab-b", APEX) + ".",
        legacy_instance_name("lab-b", APEX) + ".",
    }


def test_serials_bump_only_for_changed_zones_and_survive_a_restart(tmp_path: Path):
    settings = make_settings()
    pub = ZonePublisher(tmp_path, settings)
    a, b = service("lab-a"), service("lab-b", lat=-33.86, lon=151.2)  # Pittsburgh (dp), Sydney (r3)
    first = pub.publish(PublishedSet(APEX, 1, (a,)))
    assert len(first.written) == len(pub.origins())
    second = pub.publish(PublishedSet(APEX, 2, (a, b)))
    home_b, ptr_b = shard_origin(instance_shard("lab-b"), APEX), shard_origin(b.cells[0][:2], APEX)
    assert set(second.written) == {legacy_instance_zone(APEX), home_b, ptr_b}
    assert second.serials[ptr_b] > first.serials[ptr_b]
    assert second.serials[shard_origin(a.cells[0][:2], APEX)] == first.serials[shard_origin(a.cells[0][:2], APEX)]
    assert second.serials[APEX] == first.serials[APEX]
    # A new process on the same directory: same snapshot writes nothing, a change continues the serial.
    again = ZonePublisher(tmp_path, settings)
    assert again.publish(PublishedSet(APEX, 3, (a, b))).written == ()
    moved = service("lab-b", lat=-33.87, lon=151.2, version=2)
    third = again.publish(PublishedSet(APEX, 4, (a, moved)))
    assert third.serials[ptr_b] > second.serials[ptr_b]


def _bodies(zone_dir: Path) -> dict[str, str]:
    """Each zone's records without the header and SOA (serials differ between publishers)."""
    out = {}
    for p in zone_dir.glob("db.*"):
        lines = p.read_text().splitlines()
        body = [ln for ln in lines[7:] if ln != "; signed" and " IN RRSIG " not in ln]
        out[p.name] = "\n".join(body)
    return out


@pytest.mark.parametrize("signed", [False, True])
def test_incremental_publishes_equal_a_fresh_render(tmp_path: Path, signed: bool):
    """After many random changes (snapshots and change sets), the files say exactly what a fresh
    publisher writes for the last set, NSEC chains included."""
    key = [generate_key(tmp_path / "keys", APEX)] if signed else []
    rng = random.Random(4)
    places = [(40.44, -79.94), (40.70, -73.70), (-33.86, 151.2), (48.85, 2.35), (37.77, -122.42)]
    pub = ZonePublisher(tmp_path / "inc", make_settings(), key)
    current: dict[str, object] = {}
    pub.publish(PublishedSet(APEX, 0, (), cursor=0))
    for gen in range(1, 40):
        ups, gone = [], []
        for _ in range(rng.randint(1, 3)):
            sid = f"s{rng.randrange(12)}"
            if sid in current and rng.random() < 0.3:
                del current[sid]
                gone.append(sid)
            else:
                lat, lon = rng.choice(places)
                current[sid] = service(sid, lat + rng.uniform(0, 0.01), lon, version=gen + 1)
                ups.append(current[sid])
        if gen % 5:
            pub.apply_changes(PublishedChanges(APEX, gen, gen - 1, gen, tuple(ups), tuple(gone)))
        else:
            pub.publish(PublishedSet(APEX, gen, tuple(current.values()), cursor=gen))
    fresh = ZonePublisher(tmp_path / "fresh", make_settings(), key)
    fresh.publish(PublishedSet(APEX, 99, tuple(current.values())))
    assert _bodies(tmp_path / "inc") == _bodies(tmp_path / "fresh")
    assert any("PTR" in b for b in _bodies(tmp_path / "inc").values())
    if signed:
        assert any(" IN NSEC " in b for b in _bodies(tmp_path / "inc").values())


def test_a_restarted_signing_publisher_reuses_its_signatures(tmp_path: Path):
    key = generate_key(tmp_path / "keys", APEX)
    svcs = [service(f"s{i}", lat=40.44 + i * 0.001) for i in range(20)]
    first = ZonePublisher(tmp_path / "z", make_settings(), [key]).publish(PublishedSet(APEX, 1, tuple(svcs)))
    assert first.signatures > len(first.written)  # every zone: SOA, NS, DNSKEY, NSEC at least
    again = ZonePublisher(tmp_path / "z", make_settings(), [key])
    assert again.publish(PublishedSet(APEX, 2, tuple(svcs))).written == ()  # nothing signed, nothing written
    svcs[3] = service("s3", lat=40.443, version=2)  # a new manifest: its TXT
    r = again.publish(PublishedSet(APEX, 3, tuple(svcs)))
    assert set(r.written) == {shard_origin(instance_shard("s3"), APEX), legacy_instance_zone(APEX)}
    # The TXT, the SOA: signatures read back from the file are used for everything else.
    assert 0 < r.signatures <= 3


def _validate_every_rrset(z: dns.zone.Zone, origin: str, now: float) -> int:
    """Validate every signed RRset of a zone with dnspython's validator and its DNSKEY; how many."""
    keys = {dns.name.from_text(origin + "."): z.find_rdataset(origin + ".", "DNSKEY")}
    count = 0
    for name, node in z.nodes.items():
        for rds in node.rdatasets:
            sig = node.get_rdataset(dns.rdataclass.IN, dns.rdatatype.RRSIG, rds.rdtype)
            if rds.rdtype != dns.rdatatype.RRSIG and sig is not None:
                dns.dnssec.validate((name, rds), (name, sig), keys, now=now)
                count += 1
    return count


def test_zone_files_write_each_owner_once_and_every_signature_validates(tmp_path: Path):
    """The files are compact (docs/dns.md, "Zone files"): owners relative to $ORIGIN, each written
    once, its records on the lines after it. dnspython's own parser and DNSSEC validator, not the
    publisher's code, read them: every RRset of every signed zone validates with the zone's DNSKEY."""
    key = generate_key(tmp_path / "keys", APEX)
    svcs = [service(f"s{i}", lat=40.44 + i * 0.0007, lon=-79.94 + i * 0.0011) for i in range(30)]
    pub = ZonePublisher(tmp_path / "z", make_settings(), [key], clock=lambda: 1_800_000_000.0)
    pub.publish(PublishedSet(APEX, 1, tuple(svcs)))
    validated = 0
    for origin in pub.origins():
        path = tmp_path / "z" / zone_file_name(origin)
        body, _, signed = path.read_text().partition("\n; signed\n")
        for part in (body, signed):  # one group per owner in each (the origin: SOA first, then sorted)
            explicit = [ln.split(" ", 1)[0] for ln in part.splitlines() if ln and ln[0] not in " ;$"]
            others = [o for o in explicit if o != "@"]
            assert len(others) == len(set(others)) and explicit.count("@") <= 2, origin
            assert not any(o.endswith("." + origin + ".") for o in explicit), origin  # relative, never absolute
        z = _load(tmp_path / "z", origin)
        if origin == legacy_instance_zone(APEX):
            assert z.get_rdataset(origin + ".", "DNSKEY") is None  # unsigned by design
            continue
        validated += _validate_every_rrset(z, origin, now=1_800_000_000)
    # SOA, NS, DNSKEY and NSEC in each signed zone, and the services' SRV, TXT and PTR sets
    assert validated > 4 * (len(pub.origins()) - 1) + 2 * len(svcs)
    # A previous version's files (every record in full form) are read back as well: a restarted
    # publisher reuses their signatures and writes the zone it changes compactly again.
    home = tmp_path / "z" / zone_file_name(shard_origin(instance_shard("s3"), APEX))
    text = home.read_text()
    head = [ln for ln in text.splitlines() if ln.startswith((";", "$"))]
    home.write_text("\n".join(head + list(expand_lines(text))) + "\n")
    (tmp_path / "z" / RESTART_STATE_FILE).unlink()
    again = ZonePublisher(tmp_path / "z", make_settings(), [key], clock=lambda: 1_800_000_100.0)
    assert again.publish(PublishedSet(APEX, 2, tuple(svcs))).written == ()
    svcs[3] = service("s3", lat=40.4421, lon=-79.9367, version=2)  # a new manifest: its TXT only
    r = again.publish(PublishedSet(APEX, 3, tuple(svcs)))
    assert home.name[3:] in r.written and r.signatures <= 3  # TXT, SOA (and the NSEC it may shift)
    assert not any(ln.split(" ", 1)[0].endswith(f".{home.name[3:]}.") for ln in home.read_text().splitlines())
    assert _validate_every_rrset(_load(tmp_path / "z", home.name[3:]), home.name[3:], now=1_800_000_100) > 0
    # A file edited behind the publisher's back into nonsense (an RRSIG time that is no time) costs
    # its signatures, not the publication: the zone is signed afresh.
    home.write_text(re.sub(r" RRSIG (\S+ \S+ \S+ \S+) \d{14} ", r" RRSIG \1 2026xx ", home.read_text(), count=1))
    (tmp_path / "z" / RESTART_STATE_FILE).unlink()
    third = ZonePublisher(tmp_path / "z", make_settings(), [key], clock=lambda: 1_800_000_200.0)
    svcs[3] = service("s3", lat=40.4421, lon=-79.9367, version=3)
    r = third.publish(PublishedSet(APEX, 4, tuple(svcs)))
    assert home.name[3:] in r.written and r.signatures > 3  # every RRset of that zone signed again
    assert _validate_every_rrset(_load(tmp_path / "z", home.name[3:]), home.name[3:], now=1_800_000_200) > 0


@pytest.mark.parametrize("signed", [False, True])
def test_bind_and_nsd_load_the_files_and_bind_verifies_every_signature(tmp_path: Path, signed: bool):
    """Parsers we did not write read the publisher's files: BIND's zone checker (bind9-utils, which
    the set-up installs) loads each populated zone, an empty shard, the apex (with its delegations,
    DS records and the glue of a delegated name server) and the version-1 zone, and so does NSD's
    where the nsd package is installed; BIND's dnssec-verify checks every RRSIG and that the NSEC
    chain is complete (-z: our one key signs everything)."""
    tools = {t: shutil.which(t) for t in ("named-checkzone", "dnssec-verify")}
    missing = [t for t, path in tools.items() if path is None]
    if missing:
        pytest.fail(f"{missing} not installed (deploy/dev-setup.sh installs bind9-utils)")
    checkers = [[tools["named-checkzone"], "-i", "local"]]
    if shutil.which("nsd-checkzone"):  # optional: the nsd package brings a daemon the set-up leaves out
        checkers.append([shutil.which("nsd-checkzone")])
    keys = [generate_key(tmp_path / "keys", APEX)] if signed else []
    svcs = [service(f"s{i}", lat=40.44 + i * 0.0009, lon=-79.94 + i * 0.0013) for i in range(25)]
    svcs.append(service("far", lat=-33.87, lon=151.21))
    pub = ZonePublisher(tmp_path / "z", make_settings(), keys)
    pub.publish(PublishedSet(APEX, 1, tuple(svcs)))
    populated = {o for o in pub.origins() if " PTR " in (tmp_path / "z" / zone_file_name(o)).read_text()}
    populated |= {shard_origin(instance_shard(s.instance.service_id), APEX) for s in svcs}
    chosen = sorted(populated | {APEX, legacy_instance_zone(APEX), shard_origin("zz", APEX)})
    assert len(chosen) > 10
    for origin in chosen:
        path = str(tmp_path / "z" / zone_file_name(origin))
        for checker in checkers:
            cmd = [*checker, origin, path]
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            assert run.returncode == 0, (cmd, run.stdout, run.stderr)
        if signed and origin != legacy_instance_zone(APEX):
            cmd = [tools["dnssec-verify"], "-z", "-o", origin, path]
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            assert run.returncode == 0 and "Zone fully signed" in run.stderr + run.stdout, (cmd, run.stderr)


def test_signatures_are_renewed_before_they_expire(tmp_path: Path):
    key = generate_key(tmp_path / "keys", APEX)
    now = [1_800_000_000.0]
    pub = ZonePublisher(tmp_path / "z", make_settings(signature_days=14, resign_days=7), [key], clock=lambda: now[0])
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"),)))
    assert pub.maintain() is None
    now[0] += 6 * 86400
    assert pub.maintain() is None
    now[0] += 2 * 86400  # 8 days later: less than 7 left on every signature
    r = pub.maintain()
    assert r is not None and len(r.written) == len(pub.origins()) - 1  # all but the unsigned version-1 zone
    z = _load(tmp_path / "z", APEX)
    sig = z.find_rdataset(APEX + ".", "RRSIG", "SOA")[0]
    assert sig.expiration > now[0] + 13 * 86400
    assert pub.maintain() is None


def test_delegating_a_first_character_removes_its_shard_files(tmp_path: Path):
    pub = ZonePublisher(tmp_path, make_settings(delegations=[]))
    pub.publish(PublishedSet(APEX, 1, ()))
    assert (tmp_path / zone_file_name(shard_origin("9q", APEX))).exists()
    later = ZonePublisher(tmp_path, make_settings())
    result = later.publish(PublishedSet(APEX, 2, ()))
    assert set(result.removed) == {shard_origin("9" + c, APEX) for c in geocell.ALPHABET}
    assert not (tmp_path / zone_file_name(shard_origin("9q", APEX))).exists()
    (tmp_path / "db.unrelated.example").write_text("; someone else's file\n")
    later.publish(PublishedSet(APEX, 3, (service("lab-a"),)))
    assert (tmp_path / "db.unrelated.example").exists()  # files without our marker are never touched


def test_turning_version_1_names_off_removes_their_zone(tmp_path: Path):
    ZonePublisher(tmp_path, make_settings()).publish(PublishedSet(APEX, 1, (service("lab-a"),)))
    later = ZonePublisher(tmp_path, make_settings(legacy_names=False))
    r = later.publish(PublishedSet(APEX, 2, (service("lab-a"),)))
    assert r.removed == (legacy_instance_zone(APEX),)
    shard = _load(tmp_path, shard_origin(service("lab-a").cells[0][:2], APEX))
    targets = {
        x.target.to_text() for x in shard.find_rdataset(browse_name(service("lab-a").cells[0], APEX) + ".", "PTR")
    }
    assert targets == {instance_name("lab-a", APEX) + "."}
    assert _load(tmp_path, APEX).get_rdataset(legacy_instance_zone(APEX) + ".", "NS") is None


def test_dnssec_publishes_ds_for_each_signed_child(tmp_path: Path):
    key = generate_key(tmp_path / "keys", APEX)
    pub = ZonePublisher(tmp_path / "z", make_settings(), [key])
    pub.publish(PublishedSet(APEX, 1, ()))
    apex = _load(tmp_path / "z", APEX)
    for child in pub.origins()[1:]:
        ds = apex.get_rdataset(child + ".", "DS")
        if child == legacy_instance_zone(APEX):
            assert ds is None  # served unsigned: an insecure delegation, proven by the apex's NSEC
        else:
            assert key.ds(child) in set(ds)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"apex": "bad..name"}, "apex"),
        ({"nameservers": []}, "nameservers"),
        ({"nameservers": [{"name": f"ns1.{APEX}"}]}, "needs addresses"),
        ({"nameservers": [{"name": "ns1.other.example", "addresses": ["300.1.1.1"]}]}, "not an IPv4 or IPv6"),
        ({"nameservers": [{"name": "ns1.other.example", "addresses": ["192.0.2.1"]}]}, "outside the apex"),
        ({"delegations": [{"prefix": "dr5!", "nameservers": [{"name": "ns.x.example"}]}]}, "geohash alphabet"),
        (
            {
                "delegations": [
                    {"prefix": "dr5", "nameservers": [{"name": "ns.x.example"}]},
                    {"prefix": "dr5x", "nameservers": [{"name": "ns.y.example"}]},
                ]
            },
            "nest",
        ),
        (
            {
                "delegations": [
                    {"prefix": "dr5x", "nameservers": [{"name": "ns.x.example", "addresses": ["192.0.2.1"]}]}
                ]
            },
            "no glue",
        ),
        ({"refresh": 1}, "refresh"),
        ({"colour": "blue"}, "colour"),
    ],
)
def test_bad_settings_name_the_problem(change: dict, message: str):
    with pytest.raises(SettingsError, match=message):
        make_settings(**change)


def test_glue_below_a_cut_is_refused_when_signing(tmp_path: Path):
    """CoreDNS's file plugin takes the glue name for the predecessor of the names after it and
    then sends no NSEC: a validator fails there. Unsigned, such glue is fine."""
    glue = {"prefix": "9", "nameservers": [{"name": f"ns.9.{APEX}", "addresses": ["192.0.2.9"]}]}
    settings = make_settings(delegations=[glue])
    ZonePublisher(tmp_path / "a", settings).publish(PublishedSet(APEX, 1, ()))
    assert _load(tmp_path / "a", APEX).find_rdataset(f"ns.9.{APEX}.", "A")[0].address == "192.0.2.9"
    with pytest.raises(SettingsError, match="must not lie inside"):
        ZonePublisher(tmp_path / "b", settings, [generate_key(tmp_path / "keys", APEX)])


def test_apex_name_server_inside_a_child_zone_is_refused(tmp_path: Path):
    settings = make_settings(nameservers=[{"name": f"ns1.r.d.{APEX}", "addresses": ["192.0.2.1"]}])
    with pytest.raises(SettingsError, match="inside the child zone"):
        ZonePublisher(tmp_path, settings)


def test_settings_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    toml = tmp_path / "dns.toml"
    toml.write_text(f'apex = "{APEX}"\n[[nameservers]]\nname = "ns1.{APEX}"\naddresses = ["127.0.0.1", "::1"]\n')
    assert load_settings(toml).nameservers[0].addresses == ("127.0.0.1", "::1")
    js = tmp_path / "dns.json"
    js.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": "ns.other.example"}]}))
    monkeypatch.setenv("OPENFLAME_DNS_CONFIG", str(js))
    assert load_settings().apex == APEX
    (tmp_path / "broken.toml").write_text("apex = ")
    with pytest.raises(SettingsError, match="does not parse"):
        load_settings(tmp_path / "broken.toml")
    monkeypatch.delenv("OPENFLAME_DNS_CONFIG")
    with pytest.raises(SettingsError, match="OPENFLAME_DNS_CONFIG"):
        load_settings()
    pub = publisher_from_registry(object(), str(tmp_path / "z"), config=str(toml))
    assert pub.apex == APEX

    class Reg:
        apex = "elsewhere.example.org"

    with pytest.raises(SettingsError, match="differs"):
        publisher_from_registry(Reg(), str(tmp_path / "z"), config=str(toml))


def test_keys_round_trip_and_bad_key_files(tmp_path: Path):
    key = generate_key(tmp_path, APEX)
    assert os.stat(f"{key.base}.private").st_mode & 0o777 == 0o600
    assert load_key(f"{key.base}.key") == key
    assert find_keys(tmp_path) == [key]
    os.unlink(f"{key.base}.private")
    with pytest.raises(KeyFileError, match="missing"):
        load_key(key.base)
    with pytest.raises(KeyFileError, match="does not exist"):
        find_keys(tmp_path / "nothing-here")
    (tmp_path / "empty").mkdir()
    with pytest.raises(KeyFileError, match="no K"):
        find_keys(tmp_path / "empty")
    (tmp_path / "Kbad.key").write_text("not a key\n")
    (tmp_path / "Kbad.private").write_text("")
    with pytest.raises(KeyFileError, match="not a DNSKEY"):
        load_key(tmp_path / "Kbad")


def test_corefile_serves_every_zone_with_its_own_block(tmp_path: Path):
    """The file backend: a server block per zone (the default, ofzones, is one block: test_ofzones.py)."""
    text = render_corefile(
        CorefileOptions(
            tmp_path, [APEX, f"r.d.{APEX}"], 5300, transfer_to=["192.0.2.53"], ready_port=8181, backend="file"
        )
    )
    assert f"{APEX}:5300 {{" in text and f"r.d.{APEX}:5300 {{" in text
    assert text.count("    file ") == 2 and text.count("reload 1s") == 2 and text.count("reload_by_mtime") == 2
    assert text.count("ready 127.0.0.1:8181") == 1  # only one ready per listener
    assert "to 192.0.2.53" in text
    assert "dnssec" not in text and "cache" not in text  # the zones come signed; no cache in front


def test_cli_init_keygen_and_print_corefile(tmp_path: Path):
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}]}))
    runner = CliRunner()
    r = runner.invoke(app, ["dns", "keygen", "--keys", str(tmp_path / "keys"), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert "IN DS" in r.output
    args = ["dns", "serve", "--zones", str(tmp_path / "z"), "--port", "5399", "--keys", str(tmp_path / "keys")]
    r = runner.invoke(app, ["dns", "init", "--zones", str(tmp_path / "z"), "--config", str(cfg)])
    assert r.exit_code == 0, r.output
    assert len(served_origins(tmp_path / "z")) == 1 + 1024 + 1
    r = runner.invoke(app, [*args, "--print-corefile"])
    assert r.exit_code == 0 and "is not signed" in r.output  # --keys warns about unsigned zones
    r = runner.invoke(
        app, ["dns", "init", "--zones", str(tmp_path / "zs"), "--config", str(cfg), "--keys", str(tmp_path / "keys")]
    )
    assert r.exit_code == 0, r.output
    args[3] = str(tmp_path / "zs")
    r = runner.invoke(app, [*args, "--print-corefile"])
    assert r.exit_code == 0, r.output
    assert f"{APEX}:5399" in r.output and "ofzones " in r.output and "warning" not in r.output
    r = runner.invoke(app, [*args, "--print-corefile", "--backend", "file"])
    assert r.exit_code == 0 and r.output.count("    file ") == 1 + 1024 + 1 and "reload_by_mtime" in r.output
    r = runner.invoke(app, [*args, "--print-corefile", "--backend", "auto"])
    assert r.exit_code != 0 and "unknown DNS backend 'auto'" in r.output
    r = runner.invoke(app, ["dns", "serve", "--zones", str(tmp_path / "missing"), "--port", "5399"])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["dns", "init", "--zones", str(tmp_path / "z2"), "--config", str(tmp_path / "nope.json")])
    assert r.exit_code == 2 and "cannot read" in r.output


def test_cli_build_uses_the_cached_binary_or_says_what_is_wrong(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    runner = CliRunner()
    r = runner.invoke(app, ["dns", "build"])
    assert r.exit_code == 0, r.output
    assert os.access(r.output.strip().splitlines()[-1], os.X_OK)
    not_exec = tmp_path / "coredns"
    not_exec.write_text("")
    monkeypatch.setenv("OPENFLAME_COREDNS", str(not_exec))
    r = runner.invoke(app, ["dns", "build"])
    assert r.exit_code == 2 and "not an executable" in r.output


def test_registry_finds_the_dns_publisher_by_entry_point(tmp_path: Path):
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="openflame.publishers") if e.name == "dns"]
    cfg = tmp_path / "dns.json"
    cfg.write_text(json.dumps({"apex": APEX, "nameservers": [{"name": "ns.other.example"}]}))

    class RegistrySettings:
        apex = APEX

    pub = ep.load()(RegistrySettings(), zone_dir=str(tmp_path / "z"), config=str(cfg))
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"),)))
    assert (tmp_path / "z" / zone_file_name(shard_origin(instance_shard("lab-a"), APEX))).exists()


def test_signing_in_worker_processes_writes_the_same_zones(tmp_path: Path):
    """A first signed publication signs in one worker process per core (the zones are many and
    their signature caches empty); Ed25519 is deterministic, so the files are byte for byte those
    signed in the publisher's own process, and a later change is signed in-process as before."""
    key = generate_key(tmp_path / "keys", APEX)
    clock = lambda: 1_800_000_000.0  # noqa: E731
    rng = random.Random(4)
    services = [service(f"lab-{i}", rng.uniform(-50, 60), rng.uniform(-170, 170)) for i in range(60)]
    dirs = {}
    for procs in (1, 2):
        pub = ZonePublisher(tmp_path / f"z{procs}", make_settings(), [key], clock=clock, sign_processes=procs)
        first = pub.publish(PublishedSet(APEX, 1, tuple(services)))
        assert len(first.written) > 900 and first.signatures > 3000  # every zone (shards under "9" delegated)
        assert pub.zones_signed_in_workers == (len(first.written) - 1 if procs == 2 else 0)  # all but version 1
        dirs[procs] = pub
    files = sorted(p.name for p in (tmp_path / "z1").glob("db.*"))
    assert files == sorted(p.name for p in (tmp_path / "z2").glob("db.*"))
    assert all((tmp_path / "z1" / f).read_bytes() == (tmp_path / "z2" / f).read_bytes() for f in files)
    moved = service("lab-0", 10.0, 10.0)
    for pub in dirs.values():
        r = pub.publish(PublishedSet(APEX, 2, (moved, *services[1:])))
        assert 1 <= len(r.written) <= 3 and r.signatures < 60  # a handful, in this process
        assert pub.zones_signed_in_workers == (0 if pub.sign_processes == 1 else len(first.written) - 1)
    assert all((tmp_path / "z1" / f).read_bytes() == (tmp_path / "z2" / f).read_bytes() for f in files)


def _body_digests(zone_dir: Path) -> dict[str, str]:
    """Each zone file's body digest (its header says it), by file name."""
    out = {}
    for p in sorted(zone_dir.glob("db.*")):
        head = p.read_text(encoding="utf-8").split("$ORIGIN", 1)[0]
        out[p.name] = next(line.split()[-1] for line in head.splitlines() if line.startswith("; body-sha256:"))
    return out


def test_a_restarted_publisher_renders_only_what_changed_since_its_saved_state(tmp_path: Path):
    """Restart: a publisher saves, beside the zones, each service's digest and the
    zones it touches. A restarted one on the same set renders no zone at all; on a changed set it
    renders the zones the changes touch, and its files are what a publisher without the saved
    state writes (compared zone by zone); a zone edited behind its back is rendered again; a torn
    state file or other settings are not used."""
    import shutil

    from openflame.dns.zones import RESTART_STATE_FILE

    rng = random.Random(3)
    places = [(40.44, -79.94), (-33.86, 151.2), (48.85, 2.35), (37.77, -122.42), (35.68, 139.69)]
    svcs = {f"s{i}": service(f"s{i}", *rng.choice(places)) for i in range(40)}
    d = tmp_path / "zones"
    ZonePublisher(d, make_settings()).publish(PublishedSet(APEX, 1, tuple(svcs.values()), cursor=1))
    assert (d / RESTART_STATE_FILE).is_file()

    def restarted(directory: Path, services, settings=None) -> tuple[ZonePublisher, object, list[str]]:
        pub = ZonePublisher(directory, settings or make_settings())
        rendered: list[str] = []
        real = pub._prepare_zone

        def counting(origin, *a):
            rendered.append(origin)
            return real(origin, *a)

        pub._prepare_zone = counting
        return pub, pub.publish(PublishedSet(APEX, 2, tuple(services), cursor=2)), rendered

    pub, r, rendered = restarted(d, svcs.values())
    assert pub.restarted_from_saved_state and r.written == () and rendered == []

    # While it was down: one service moved, one left, one came.
    changed = dict(svcs)
    changed["s3"] = service("s3", -33.0, 151.0, version=2)
    del changed["s7"]
    changed["new"] = service("new", 48.85, 2.35)
    touched = {shard_origin(instance_shard(sid), APEX) for sid in ("s3", "s7", "new")} | {
        shard_origin(c[:2], APEX) for s in (svcs["s3"], changed["s3"], svcs["s7"], changed["new"]) for c in s.cells
    }
    cold = tmp_path / "cold"
    shutil.copytree(d, cold)
    (cold / RESTART_STATE_FILE).unlink()
    pub, r, rendered = restarted(d, changed.values())
    assert pub.restarted_from_saved_state
    assert set(rendered) == touched | {legacy_instance_zone(APEX)}, set(rendered) ^ touched
    assert set(r.written) == touched | {legacy_instance_zone(APEX)}
    cpub, cr, crendered = restarted(cold, changed.values())
    assert not cpub.restarted_from_saved_state and len(crendered) == len(cpub.origins())
    assert set(cr.written) == set(r.written)
    assert _body_digests(d) == _body_digests(cold)  # the same records in every zone

    # A zone edited behind the publisher's back (still with our header) is rendered again.
    victim = d / zone_file_name(shard_origin("dp", APEX))
    victim.write_text(victim.read_text().replace("IN PTR", "IN PTR ", 1).replace("body-sha256: ", "body-sha256: 0", 1))
    pub, r, rendered = restarted(d, changed.values())
    assert pub.restarted_from_saved_state and rendered == [shard_origin("dp", APEX)]
    assert _body_digests(d) == _body_digests(cold)

    # A torn state file, or other settings: every zone rendered, and the same files.
    state = d / RESTART_STATE_FILE
    state.write_bytes(state.read_bytes()[:1000])
    pub, r, rendered = restarted(d, changed.values())
    assert not pub.restarted_from_saved_state and len(rendered) == len(pub.origins()) and r.written == ()
    pub, r, rendered = restarted(d, changed.values(), make_settings(legacy_interval=5))
    assert not pub.restarted_from_saved_state and len(rendered) == len(pub.origins())
    assert _body_digests(d) == _body_digests(cold)


def test_a_publication_pauses_the_collector_and_gives_it_back_even_when_a_write_fails(tmp_path: Path, monkeypatch):
    """The publisher renders with the cyclic collector paused (docs/decisions.md): it is paused
    while zones are written, and enabled again after a publication, after a change set and after a
    write that raised, so a failed publication never leaves the registry's process without it."""
    import gc

    import openflame.dns.zones as zones_mod

    assert gc.isenabled()
    seen: list[bool] = []
    real = zones_mod.replace_file

    def watched(src: str, dst: Path) -> None:
        seen.append(gc.isenabled())
        real(src, dst)

    monkeypatch.setattr(zones_mod, "replace_file", watched)
    pub = ZonePublisher(tmp_path, make_settings())
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"),), cursor=1))
    assert seen and not any(seen) and gc.isenabled()

    def broken(src: str, dst: Path) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(zones_mod, "replace_file", broken)
    with pytest.raises(OSError):
        pub.apply_changes(PublishedChanges(APEX, 2, 1, 2, (service("lab-b", lat=-33.86, lon=151.2),)))
    assert gc.isenabled()
    monkeypatch.setattr(zones_mod, "replace_file", real)
    r = pub.publish(PublishedSet(APEX, 3, (service("lab-a"), service("lab-b", lat=-33.86, lon=151.2)), cursor=2))
    assert shard_origin(instance_shard("lab-b"), APEX) in r.written and gc.isenabled()
