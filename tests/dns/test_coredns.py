"""End to end: snapshots published through ZonePublisher, served by a real CoreDNS, queried with dnspython."""

from __future__ import annotations

import hashlib

import dns.dnssec
import dns.flags
import dns.name
import dns.query
import dns.rcode
import dns.rdataclass
import dns.rdatatype
import dns.rrset
import dns.zone
import pytest
from shapely.geometry import box

from openflame.dns import zones as zones_mod
from openflame.dns.zones import RenderError, instance_zone, shard_origin, zone_file_name
from openflame.protocol import dnssd, geocell
from openflame.protocol.covering import cover_polygon
from openflame.protocol.dnssd import NEGATIVE_TTL, browse_name, instance_name, parse_instance
from openflame.protocol.publication import PublishedService, PublishedSet

from .conftest import APEX, DnsEnv

# A 100 m x 100 m building in Pittsburgh (geohash dppn...).
LAT, LON = 40.4433, -79.9436
DLAT, DLON = 100 / 111_320, 100 / (111_320 * 0.761)


def service(sid: str, lat: float = LAT, lon: float = LON, port: int = 443, version: int = 1) -> PublishedService:
    cov = cover_polygon(box(lon, lat, lon + DLON, lat + DLAT))
    digest = hashlib.sha256(f"{sid}-{version}".encode()).hexdigest()
    inst = dnssd.ServiceInstance(
        sid, f"node.{sid}.example.com", port, f"https://reg.example.org/m/{sid}", digest, version
    )
    return PublishedService(inst, cov.cells)


def ptr_targets(env: DnsEnv, cell: str) -> tuple[int, set[str]]:
    r = env.query(browse_name(cell, APEX), "PTR")
    return r.rcode(), {rd.to_text() for rrs in r.answer for rd in rrs}


def neighbourhood(cells: tuple[str, ...]) -> set[str]:
    """Siblings of the covering cells and their ancestors' siblings: the cells it must not touch."""
    out = set()
    for c in cells:
        for i in range(1, len(c) + 1):
            out.update(geocell.children(c[: i - 1]) if i > 1 else geocell.children(""))
    return out - set(cells) - {a for c in cells for a in geocell.ancestors(c)} - {"9"}


def test_service_appears_at_every_cell_of_its_covering_and_nowhere_else(dns_env: DnsEnv):
    svc = service("lab-a")
    assert len(svc.cells) >= 2
    dns_env.publish([svc])
    target = instance_name("lab-a", APEX) + "."
    dns_env.wait_for(lambda: ptr_targets(dns_env, svc.cells[0]) == (dns.rcode.NOERROR, {target}))
    for cell in svc.cells:
        assert ptr_targets(dns_env, cell) == (dns.rcode.NOERROR, {target}), cell
    for cell in sorted(neighbourhood(svc.cells)):
        rcode, targets = ptr_targets(dns_env, cell)
        assert targets == set() and rcode == dns.rcode.NXDOMAIN, cell
    # The instance records parse back, with the protocol's parser, to what was published.
    srv = dns_env.query(target, "SRV").answer[0]
    txt = dns_env.query(target, "TXT").answer[0]
    assert parse_instance("lab-a", srv[0], list(txt[0].strings)) == svc.instance
    assert srv.ttl == dnssd.INSTANCE_TTL
    assert dns_env.query(browse_name(svc.cells[0], APEX), "PTR").answer[0].ttl == dnssd.CELL_TTL


def test_removed_service_disappears_and_only_changed_zones_are_rewritten(dns_env: DnsEnv):
    a, b = service("lab-a"), service("lab-b", lat=LAT + 0.01)
    dns_env.publish([a, b])
    tb = instance_name("lab-b", APEX) + "."
    dns_env.wait_for(lambda: tb in ptr_targets(dns_env, b.cells[0])[1])
    shard = shard_origin(a.cells[0][0], APEX)
    serial_before = dns_env.query(shard, "SOA").answer[0][0].serial
    result = dns_env.publish([a])  # lab-b deregistered (or its lease lapsed)
    assert set(result.written) == {shard, instance_zone(APEX)}
    dns_env.wait_for(lambda: ptr_targets(dns_env, b.cells[0])[1] == set())
    for cell in b.cells:
        if cell not in a.cells:
            assert ptr_targets(dns_env, cell)[0] == dns.rcode.NXDOMAIN
    dns_env.wait_for(lambda: dns_env.query(tb, "SRV").rcode() == dns.rcode.NXDOMAIN)
    assert dns_env.query(shard, "SOA").answer[0][0].serial > serial_before
    assert ptr_targets(dns_env, a.cells[0])[1] == {instance_name("lab-a", APEX) + "."}
    # The same snapshot again changes nothing on disk.
    assert dns_env.publish([a]).written == ()


def test_empty_cell_is_nxdomain_with_the_soa(dns_env: DnsEnv):
    empty = "u4pruyd"  # shard "u", nothing published there
    r = dns_env.query(browse_name(empty, APEX), "PTR")
    assert r.rcode() == dns.rcode.NXDOMAIN
    assert r.answer == []
    soa = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.SOA]
    assert len(soa) == 1
    assert soa[0].name.to_text() == shard_origin("u", APEX) + "."
    assert soa[0][0].minimum == NEGATIVE_TTL
    assert soa[0].ttl <= NEGATIVE_TTL  # RFC 2308: negative TTL = min(SOA TTL, MINIMUM)


def _rrset_and_sig(msg, name: str, rdtype: str):
    n = dns.name.from_text(name)
    rrset = msg.find_rrset(msg.answer, n, dns.rdataclass.IN, dns.rdatatype.from_text(rdtype))
    sig = msg.find_rrset(msg.answer, n, dns.rdataclass.IN, dns.rdatatype.RRSIG, dns.rdatatype.from_text(rdtype))
    return rrset, sig


def test_signed_answers_validate_along_the_chain(dns_env: DnsEnv):
    svc = service("lab-a")
    dns_env.publish([svc])
    bname = browse_name(svc.cells[0], APEX) + "."
    dns_env.wait_for(lambda: bool(dns_env.query(bname, "PTR").answer))
    shard = shard_origin(svc.cells[0][0], APEX) + "."
    apex = APEX + "."

    def keys_of(zone: str):
        msg = dns_env.query(zone, "DNSKEY", dnssec=True, tcp=True)
        rrset, sig = _rrset_and_sig(msg, zone, "DNSKEY")
        dns.dnssec.validate(rrset, sig, {dns.name.from_text(zone): rrset})  # self-signed key set
        return rrset

    apex_keys, shard_keys = keys_of(apex), keys_of(shard)
    ptr, ptr_sig = _rrset_and_sig(dns_env.query(bname, "PTR", dnssec=True, tcp=True), bname, "PTR")
    dns.dnssec.validate(ptr, ptr_sig, {dns.name.from_text(shard): shard_keys})
    # The apex vouches for the shard's key with a signed DS.
    ds, ds_sig = _rrset_and_sig(dns_env.query(shard, "DS", dnssec=True, tcp=True), shard, "DS")
    dns.dnssec.validate(ds, ds_sig, {dns.name.from_text(apex): apex_keys})
    assert dns.dnssec.make_ds(shard, shard_keys[0], "SHA256") in set(ds)
    # A forged answer does not validate.
    forged = dns.rrset.from_text(bname, ptr.ttl, "IN", "PTR", f"evil._openflame._tcp.{APEX}.")
    with pytest.raises(dns.dnssec.ValidationFailure):
        dns.dnssec.validate(forged, ptr_sig, {dns.name.from_text(shard): shard_keys})
    # The instance's SRV validates under the instance zone.
    inst = instance_name("lab-a", APEX) + "."
    srv, srv_sig = _rrset_and_sig(dns_env.query(inst, "SRV", dnssec=True, tcp=True), inst, "SRV")
    izone = instance_zone(APEX) + "."
    dns.dnssec.validate(srv, srv_sig, {dns.name.from_text(izone): keys_of(izone)})


def test_axfr_returns_the_zone(dns_env: DnsEnv):
    svc = service("lab-a")
    dns_env.publish([svc])
    shard = shard_origin(svc.cells[0][0], APEX)
    bname = browse_name(svc.cells[0], APEX) + "."
    dns_env.wait_for(lambda: bool(dns_env.query(bname, "PTR").answer))
    zone = dns.zone.from_xfr(
        dns.query.xfr("127.0.0.1", shard + ".", port=dns_env.port, timeout=5, relativize=False), relativize=False
    )
    on_disk = dns.zone.from_file(str(dns_env.zone_dir / zone_file_name(shard)), origin=shard + ".", relativize=False)
    assert zone == on_disk  # same records, same serial
    for cell in svc.cells:
        rds = zone.find_rdataset(browse_name(cell, APEX) + ".", "PTR")
        assert {rd.to_text() for rd in rds} == {instance_name("lab-a", APEX) + "."}


def test_delegated_prefix_answers_with_a_referral(dns_env: DnsEnv):
    # A service whose covering lies in the delegated campus: its PTRs there are not ours to serve.
    campus = service("campus-lab", lat=40.70, lon=-73.70)  # geohash dr5x...
    assert all(c.startswith("dr5x") for c in campus.cells)
    result = dns_env.publish([campus])
    assert result.skipped_delegated == len(campus.cells)
    cell = campus.cells[0]
    dns_env.wait_for(lambda: dns_env.query(instance_name("campus-lab", APEX), "SRV").answer != [])
    r = dns_env.query(browse_name(cell, APEX), "PTR")
    assert r.rcode() == dns.rcode.NOERROR and r.answer == []
    assert not r.flags & dns.flags.AA
    ns = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.NS]
    assert ns and ns[0].name.to_text() == geocell.cell_to_name("dr5x", APEX) + "."
    assert {rd.target.to_text() for rd in ns[0]} == {"ns1.campus.example.edu.", "ns2.campus.example.edu."}
    # A delegated first character, with glue for its in-bailiwick name server.
    r = dns_env.query(browse_name("9q8yyk8", APEX), "PTR")
    ns = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.NS]
    assert ns and {rd.target.to_text() for rd in ns[0]} == {f"ns.9.{APEX}."}
    glue = [rrs for rrs in r.additional if rrs.rdtype == dns.rdatatype.A]
    assert glue and glue[0].name.to_text() == f"ns.9.{APEX}." and glue[0][0].address == "192.0.2.9"


class _ExplodingServices(tuple):
    def __iter__(self):
        yield from super().__iter__()
        raise RuntimeError("registry crashed mid-snapshot")


def test_broken_render_leaves_the_old_zone_served(dns_env: DnsEnv, monkeypatch: pytest.MonkeyPatch):
    good = service("lab-a")
    dns_env.publish([good])
    bname = browse_name(good.cells[0], APEX) + "."
    target = {instance_name("lab-a", APEX) + "."}
    dns_env.wait_for(lambda: ptr_targets(dns_env, good.cells[0])[1] == target)
    before = {p.name: p.read_bytes() for p in dns_env.zone_dir.iterdir()}

    bad_cell = PublishedService(service("lab-b").instance, ("dppn!x",))
    bad_txt = PublishedService(service("lab-c").instance, good.cells)
    object.__setattr__(bad_txt.instance, "manifest_url", "https://reg.example.org/" + "x" * 300)
    dup = PublishedService(service("lab-a", port=8443).instance, good.cells)
    for broken in ([good, bad_cell], [good, bad_txt], [good, dup]):
        with pytest.raises(RenderError):
            dns_env.publish(broken)
    with pytest.raises(RenderError, match="crashed mid-snapshot"):
        dns_env.publisher.publish(PublishedSet(APEX, 98, _ExplodingServices((good, service("lab-d")))))
    with pytest.raises(RenderError, match="apex"):
        dns_env.publisher.publish(PublishedSet("other.example.org", 99, ()))
    after = {p.name: p.read_bytes() for p in dns_env.zone_dir.iterdir()}
    assert after == before  # nothing written, no temp file left
    assert ptr_targets(dns_env, good.cells[0])[1] == target

    # A crash between two file writes: each file is whole (old or new), and the next publish converges.
    real_write = zones_mod.write_atomic
    calls = []

    def crash_after_first(path, data, mode=0o644):
        if calls:
            raise OSError("disk full")
        calls.append(path)
        real_write(path, data, mode)

    monkeypatch.setattr(zones_mod, "write_atomic", crash_after_first)
    moved = service("lab-a", lat=LAT + 0.02, version=2)
    with pytest.raises(OSError):
        dns_env.publish([moved])
    assert dns_env.query(bname, "PTR").rcode() == dns.rcode.NOERROR  # old shard still served
    monkeypatch.setattr(zones_mod, "write_atomic", real_write)
    dns_env.publish([moved])
    dns_env.wait_for(lambda: ptr_targets(dns_env, moved.cells[0])[1] == target)
    dns_env.wait_for(lambda: ptr_targets(dns_env, good.cells[0])[0] == dns.rcode.NXDOMAIN)
    assert not [p for p in dns_env.zone_dir.iterdir() if p.name.endswith(".tmp")]
