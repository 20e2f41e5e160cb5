"""End to end: snapshots published through ZonePublisher, served by a real CoreDNS, queried with dnspython."""

from __future__ import annotations

import socket
import threading

import dns.dnssec
import dns.exception
import dns.flags
import dns.message
import dns.name
import dns.opcode
import dns.query
import dns.rcode
import dns.rdataclass
import dns.rdatatype
import dns.rrset
import dns.zone
import pytest

from openflame.common.processes import free_port
from openflame.dns import zones as zones_mod
from openflame.dns.coredns import CoreDnsServer, CorefileOptions
from openflame.dns.zones import RenderError, ZonePublisher, legacy_instance_zone, shard_origin, zone_file_name
from openflame.protocol import dnssd, geocell
from openflame.protocol.dnssd import NEGATIVE_TTL, browse_name, instance_name, legacy_instance_name, parse_instance
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

from .conftest import APEX, DnsEnv, make_settings
from .helpers import LAT, service


def ptr_targets(env: DnsEnv, cell: str) -> tuple[int, set[str]]:
    r = env.query(browse_name(cell, APEX), "PTR")
    return r.rcode(), {rd.to_text() for rrs in r.answer for rd in rrs}


def both_names(sid: str) -> set[str]:
    return {instance_name(sid, APEX) + ".", legacy_instance_name(sid, APEX) + "."}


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
    dns_env.wait_for(lambda: ptr_targets(dns_env, svc.cells[0]) == (dns.rcode.NOERROR, both_names("lab-a")))
    for cell in svc.cells:
        assert ptr_targets(dns_env, cell) == (dns.rcode.NOERROR, both_names("lab-a")), cell
    for cell in sorted(neighbourhood(svc.cells)):
        rcode, targets = ptr_targets(dns_env, cell)
        assert targets == set() and rcode == dns.rcode.NXDOMAIN, cell
    # Both instance names answer, and parse back, with the protocol's parser, to what was published:
    # version 2 under its shard with txtvers=2, version 1 under the apex with txtvers=1.
    for name, txtvers in ((instance_name("lab-a", APEX), "2"), (legacy_instance_name("lab-a", APEX), "1")):
        srv = dns_env.query(name, "SRV").answer[0]
        txt = dns_env.query(name, "TXT").answer[0]
        assert parse_instance("lab-a", srv[0], list(txt[0].strings)) == svc.instance
        assert f"txtvers={txtvers}".encode() in txt[0].strings
        assert srv.ttl == dnssd.INSTANCE_TTL
    assert dns_env.query(browse_name(svc.cells[0], APEX), "PTR").answer[0].ttl == dnssd.CELL_TTL


def test_removed_service_disappears_and_only_its_zones_are_rewritten(dns_env: DnsEnv):
    a, b = service("lab-a"), service("lab-b", lat=LAT + 0.01)
    dns_env.publish([a, b])
    tb = instance_name("lab-b", APEX)
    dns_env.wait_for(lambda: tb + "." in ptr_targets(dns_env, b.cells[0])[1])
    ptr_zone = shard_origin(b.cells[0][:2], APEX)
    inst_zone = shard_origin(dnssd.instance_shard("lab-b"), APEX)
    serial_before = dns_env.query(ptr_zone, "SOA").answer[0][0].serial
    result = dns_env.publish([a])  # lab-b deregistered (or its lease lapsed)
    assert set(result.written) == {ptr_zone, inst_zone, legacy_instance_zone(APEX)}
    dns_env.wait_for(lambda: ptr_targets(dns_env, b.cells[0])[1] == set())
    for cell in b.cells:
        if cell not in a.cells:
            assert ptr_targets(dns_env, cell)[0] == dns.rcode.NXDOMAIN
    dns_env.wait_for(lambda: dns_env.query(tb, "SRV").rcode() == dns.rcode.NXDOMAIN)
    dns_env.wait_for(lambda: dns_env.query(legacy_instance_name("lab-b", APEX), "SRV").rcode() == dns.rcode.NXDOMAIN)
    assert dns_env.query(ptr_zone, "SOA").answer[0][0].serial > serial_before
    assert ptr_targets(dns_env, a.cells[0])[1] == both_names("lab-a")
    # The same snapshot again changes nothing on disk.
    assert dns_env.publish([a]).written == ()


def test_empty_cell_is_nxdomain_with_the_soa(dns_env: DnsEnv):
    empty = "u4pruyd"  # shard "u4", nothing published there
    r = dns_env.query(browse_name(empty, APEX), "PTR")
    assert r.rcode() == dns.rcode.NXDOMAIN
    assert r.answer == []
    soa = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.SOA]
    assert len(soa) == 1
    assert soa[0].name.to_text() == shard_origin("u4", APEX) + "."
    assert soa[0][0].minimum == NEGATIVE_TTL
    assert soa[0].ttl <= NEGATIVE_TTL  # RFC 2308: negative TTL = min(SOA TTL, MINIMUM)


def _rrset_and_sig(msg, name: str, rdtype: str, section: str = "answer"):
    n = dns.name.from_text(name)
    sec = getattr(msg, section)
    rrset = msg.find_rrset(sec, n, dns.rdataclass.IN, dns.rdatatype.from_text(rdtype))
    sig = msg.find_rrset(sec, n, dns.rdataclass.IN, dns.rdatatype.RRSIG, dns.rdatatype.from_text(rdtype))
    return rrset, sig


def test_signed_answers_validate_along_the_chain(dns_env: DnsEnv):
    """The publisher signs offline: apex DNSKEY -> DS of the shard -> DNSKEY of the shard -> RRSIG
    of the PTR, of the SRV and TXT of the instance, and of the NSEC that denies an empty cell."""
    svc = service("lab-a")
    dns_env.publish([svc])
    bname = browse_name(svc.cells[0], APEX) + "."
    dns_env.wait_for(lambda: bool(dns_env.query(bname, "PTR").answer))
    apex = APEX + "."

    def keys_of(zone: str):
        msg = dns_env.query(zone, "DNSKEY", dnssec=True, tcp=True)
        rrset, sig = _rrset_and_sig(msg, zone, "DNSKEY")
        dns.dnssec.validate(rrset, sig, {dns.name.from_text(zone): rrset})  # self-signed key set
        return rrset

    def vouched(zone: str):
        """The zone's keys, checked against the DS the apex signed for it."""
        ds, ds_sig = _rrset_and_sig(dns_env.query(zone, "DS", dnssec=True, tcp=True), zone, "DS")
        dns.dnssec.validate(ds, ds_sig, {dns.name.from_text(apex): apex_keys})
        keys = keys_of(zone)
        assert dns.dnssec.make_ds(zone, keys[0], "SHA256") in set(ds)
        return keys

    apex_keys = keys_of(apex)
    shard = shard_origin(svc.cells[0][:2], APEX) + "."
    ptr, ptr_sig = _rrset_and_sig(dns_env.query(bname, "PTR", dnssec=True, tcp=True), bname, "PTR")
    dns.dnssec.validate(ptr, ptr_sig, {dns.name.from_text(shard): vouched(shard)})
    # A forged answer does not validate.
    forged = dns.rrset.from_text(bname, ptr.ttl, "IN", "PTR", f"evil._openflame._tcp.{APEX}.")
    with pytest.raises(dns.dnssec.ValidationFailure):
        dns.dnssec.validate(forged, ptr_sig, {dns.name.from_text(shard): vouched(shard)})
    # The instance's SRV and TXT validate under the instance's shard.
    inst = instance_name("lab-a", APEX) + "."
    izone = shard_origin(dnssd.instance_shard("lab-a"), APEX) + "."
    for rdtype in ("SRV", "TXT"):
        rr, sig = _rrset_and_sig(dns_env.query(inst, rdtype, dnssec=True, tcp=True), inst, rdtype)
        dns.dnssec.validate(rr, sig, {dns.name.from_text(izone): vouched(izone)})
    # An empty cell: NXDOMAIN with signed NSEC records (real denial, no "black lies").
    r = dns_env.query(browse_name("u4pruyd", APEX), "PTR", dnssec=True, tcp=True)
    assert r.rcode() == dns.rcode.NXDOMAIN
    nsecs = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.NSEC]
    assert nsecs
    u4 = shard_origin("u4", APEX) + "."
    for nsec in nsecs:
        _, sig = _rrset_and_sig(r, nsec.name.to_text(), "NSEC", "authority")
        dns.dnssec.validate(nsec, sig, {dns.name.from_text(u4): vouched(u4)})


def test_axfr_returns_the_zone(dns_env: DnsEnv):
    svc = service("lab-a")
    dns_env.publish([svc])
    shard = shard_origin(svc.cells[0][:2], APEX)
    bname = browse_name(svc.cells[0], APEX) + "."
    dns_env.wait_for(lambda: bool(dns_env.query(bname, "PTR").answer))
    zone = dns.zone.from_xfr(
        dns.query.xfr("127.0.0.1", shard + ".", port=dns_env.port, timeout=5, relativize=False), relativize=False
    )
    on_disk = dns.zone.from_file(str(dns_env.zone_dir / zone_file_name(shard)), origin=shard + ".", relativize=False)
    assert zone == on_disk  # same records, same serial, signatures included
    assert zone.find_rdataset(shard + ".", "DNSKEY")
    for cell in svc.cells:
        rds = zone.find_rdataset(browse_name(cell, APEX) + ".", "PTR")
        assert {rd.to_text() for rd in rds} == both_names("lab-a")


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
    # A delegated first character; its name server's address is ours to answer, authoritatively.
    r = dns_env.query(browse_name("9q8yyk8", APEX), "PTR")
    ns = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.NS]
    assert ns and ns[0].name.to_text() == f"9.{APEX}." and {rd.target.to_text() for rd in ns[0]} == {f"ns-9.{APEX}."}
    r = dns_env.query(f"ns-9.{APEX}", "A")
    assert r.flags & dns.flags.AA and r.answer[0][0].address == "192.0.2.9"


class _ExplodingServices(tuple):
    def __iter__(self):
        yield from super().__iter__()
        raise RuntimeError("registry crashed mid-snapshot")


def _unchecked(svc: PublishedService, **fields) -> PublishedService:
    """A service whose instance bypassed the protocol's checks (as a row from an older registry could)."""
    inst = svc.instance
    for k, v in fields.items():
        object.__setattr__(inst, k, v)
    return svc


def test_a_service_that_cannot_be_rendered_is_skipped_and_never_blocks_the_others(dns_env: DnsEnv):
    """One organization's bad endpoint must not freeze publication for everyone (docs/security.md,
    finding 2): the renderer skips that one service, says why, and publishes every other change."""
    good = service("lab-a")
    other = service("museum-b", lat=LAT + 0.01)
    dns_env.publish([good, other])
    dns_env.wait_for(lambda: ptr_targets(dns_env, other.cells[0])[1] == both_names("museum-b"))
    bad = [
        _unchecked(service("spaces"), host="a b.example.org"),
        _unchecked(service("semicolon"), host="evil.net;.example.org"),
        PublishedService(service("bad-cell").instance, ("dppn!x",)),
        _unchecked(service("long-txt"), manifest_url="https://reg.example.org/" + "x" * 300),
        _unchecked(service("bad-port"), port=0),
        # A trailing newline passed every check anchored with "$" (it matches before a final
        # newline) and split a zone line: CoreDNS then refused the whole shard.
        _unchecked(service("nl-host"), host="node.example.org\n"),
        _unchecked(service("nl-sha"), manifest_sha256="ab" * 32 + "\n"),
        _unchecked(service("nl-url"), manifest_url="https://reg.example.org/m\n"),
        PublishedService(service("nl-cell").instance, ("dppn\n",)),
        PublishedService(service("lab-a", port=8443).instance, good.cells),  # a second "lab-a"
    ]
    moved = service("museum-b", lat=LAT + 0.02, version=2)  # another organization's change
    result = dns_env.publish([good, moved, *bad])
    skipped = dict(result.skipped)
    assert set(skipped) == {
        "spaces",
        "semicolon",
        "bad-cell",
        "long-txt",
        "bad-port",
        "nl-host",
        "nl-sha",
        "nl-url",
        "nl-cell",
    }  # the first "lab-a" wins
    assert "letters, digits, hyphens and dots" in skipped["spaces"]
    assert "geohash" in skipped["bad-cell"] and "251" in skipped["long-txt"] and "port" in skipped["bad-port"]
    assert {s["service_id"] for s in dns_env.publisher.status()["skipped"]} == set(skipped)
    # The other organization's change is served; the bad services are not.
    dns_env.wait_for(lambda: ptr_targets(dns_env, moved.cells[0])[1] == both_names("museum-b"))
    dns_env.wait_for(lambda: ptr_targets(dns_env, other.cells[0])[0] == dns.rcode.NXDOMAIN)
    for sid in ("spaces", "semicolon", "long-txt", "bad-port", "nl-host", "nl-sha", "nl-url"):
        assert dns_env.query(instance_name(sid, APEX), "SRV").rcode() == dns.rcode.NXDOMAIN
    for p in dns_env.zone_dir.glob("db.*"):
        text = p.read_text()
        assert "a b.example.org" not in text and "evil.net;" not in text
    # Fixed later: published, and no longer reported.
    result = dns_env.publish([good, moved, service("spaces")])
    assert result.skipped == ()
    dns_env.wait_for(lambda: dns_env.query(instance_name("spaces", APEX), "SRV").answer != [])


def test_broken_snapshot_leaves_the_old_zones_served(dns_env: DnsEnv, monkeypatch: pytest.MonkeyPatch):
    good = service("lab-a")
    dns_env.publish([good])
    bname = browse_name(good.cells[0], APEX) + "."
    dns_env.wait_for(lambda: ptr_targets(dns_env, good.cells[0])[1] == both_names("lab-a"))
    before = {p.name: p.read_bytes() for p in dns_env.zone_dir.glob("db.*")}
    with pytest.raises(RenderError, match="crashed mid-snapshot"):
        dns_env.publisher.publish(PublishedSet(APEX, 98, _ExplodingServices((good, service("lab-d")))))
    with pytest.raises(RenderError, match="apex"):
        dns_env.publisher.publish(PublishedSet("other.example.org", 99, ()))
    after = {p.name: p.read_bytes() for p in dns_env.zone_dir.glob("db.*")}
    assert after == before  # nothing written
    assert not [p for p in dns_env.zone_dir.iterdir() if p.name.endswith(".tmp")]
    assert ptr_targets(dns_env, good.cells[0])[1] == both_names("lab-a")

    # A crash between two file renames: each file is whole (old or new), and the next publish converges.
    real_replace = zones_mod.replace_file
    calls = []

    def crash_after_first(src, dst):
        if calls:
            raise OSError("disk full")
        calls.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(zones_mod, "replace_file", crash_after_first)
    moved = service("lab-a", lat=LAT + 0.02, version=2)
    with pytest.raises(OSError):
        dns_env.publish([moved])
    assert not [p for p in dns_env.zone_dir.iterdir() if p.name.endswith(".tmp")]
    assert dns_env.query(bname, "PTR").rcode() == dns.rcode.NOERROR  # old shard still served
    monkeypatch.setattr(zones_mod, "replace_file", real_replace)
    dns_env.publish([moved])
    dns_env.wait_for(lambda: ptr_targets(dns_env, moved.cells[0])[1] == both_names("lab-a"))
    dns_env.wait_for(lambda: ptr_targets(dns_env, good.cells[0])[0] == dns.rcode.NXDOMAIN)


class _Secondary:
    """A minimal secondary on loopback: answers NOTIFY, then transfers that zone by AXFR."""

    def __init__(self, primary_port: int) -> None:
        self.primary_port = primary_port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.serials: dict[str, list[int]] = {}  # zone -> serials transferred, in order
        self.zones: dict[str, dns.zone.Zone] = {}
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                data, peer = self.sock.recvfrom(4096)
            except (TimeoutError, OSError):
                continue
            q = dns.message.from_wire(data)
            if q.opcode() != dns.opcode.NOTIFY:
                continue
            r = dns.message.make_response(q)
            self.sock.sendto(r.to_wire(), peer)
            zone = q.question[0].name.to_text()
            try:
                xfr = dns.query.xfr("127.0.0.1", zone, port=self.primary_port, timeout=5, relativize=False)
                copy = dns.zone.from_xfr(xfr, relativize=False)
            except (OSError, dns.exception.DNSException):  # CoreDNS notifies as it starts; retry later
                continue
            self.zones[zone] = copy
            self.serials.setdefault(zone, []).append(copy.find_rdataset(zone, "SOA")[0].serial)

    def close(self) -> None:
        self._stop = True
        self._t.join(2)
        self.sock.close()


def test_a_secondary_is_notified_and_transfers_only_the_changed_zone(coredns_binary, tmp_path):
    """Scaling out (docs/dns.md): secondaries get NOTIFY for each zone that changed and AXFR that
    zone alone, a few kilobytes, so IXFR is not needed with small zones."""
    pub = ZonePublisher(tmp_path / "zones", make_settings(delegations=[]))
    first = pub.publish(PublishedSet(APEX, 1, (service("lab-a"),), cursor=1))
    port = free_port()
    sec = _Secondary(port)
    opts = CorefileOptions(
        tmp_path / "zones", pub.origins(), port, reload="200ms", transfer_to=[f"127.0.0.1:{sec.port}"]
    )
    try:
        with CoreDnsServer(opts, binary=coredns_binary, workdir=tmp_path / "run") as srv:
            moved = service("lab-a", port=8443, version=2)  # TXT and SRV change: the instance shard only
            result = pub.apply_changes(PublishedChanges(APEX, 2, since=1, cursor=2, upserts=(moved,)))
            shard = shard_origin(dnssd.instance_shard("lab-a"), APEX)
            assert set(result.written) == {shard, legacy_instance_zone(APEX)}
            env = DnsEnv(tmp_path / "zones", pub, srv, None, port)  # type: ignore[arg-type]
            new = {shard: result.serials[shard], legacy_instance_zone(APEX): result.serials[legacy_instance_zone(APEX)]}
            env.wait_for(lambda: all(new[z] in sec.serials.get(z + ".", ()) for z in new), timeout=15)
            srv_rr = sec.zones[shard + "."].find_rdataset(instance_name("lab-a", APEX) + ".", "SRV")
            assert srv_rr[0].port == 8443
            # Every other zone the secondary transferred (at start) still has its first serial.
            for zone, serials in sec.serials.items():
                if zone.rstrip(".") not in new:
                    assert serials == [first.serials[zone.rstrip(".")]] * len(serials), zone
    finally:
        sec.close()


def test_the_level_hint_reaches_a_client_through_coredns(dns_env: DnsEnv):
    """A service with levels carries alt= and lvl= in its version-2 TXT as CoreDNS serves it (and
    not in the version-1 TXT); the client's parser reads it back; a service without levels keeps
    its TXT as before."""
    import dataclasses

    plain = service("floor-plain", lat=LAT + 0.02)
    hint = dnssd.LevelHint(280.0, 287.0, "wgs84-ellipsoid", "gates", 0, 1)
    hinted = service("floor-hinted", lat=LAT + 0.03)
    hinted = PublishedService(dataclasses.replace(hinted.instance, level_hint=hint), hinted.cells)
    dns_env.publish([plain, hinted])
    name = instance_name("floor-hinted", APEX)
    dns_env.wait_for(lambda: bool(dns_env.query(name, "TXT").answer), timeout=30.0)
    dns_env.wait_for(lambda: bool(dns_env.query(instance_name("floor-plain", APEX), "TXT").answer), timeout=30.0)
    # The version-1 zone is written after the version-2 ones (legacy_pending): wait for it too.
    legacy = legacy_instance_name("floor-hinted", APEX)
    dns_env.wait_for(lambda: bool(dns_env.query(legacy, "TXT").answer), timeout=30.0)
    txt = dns_env.query(name, "TXT").answer[0][0].strings
    assert b"alt=280.0:287.0" in txt and b"lvl=0:1@gates" in txt
    srv = dns_env.query(name, "SRV").answer[0][0]
    assert parse_instance("floor-hinted", srv, list(txt)) == hinted.instance
    old = dns_env.query(legacy, "TXT").answer[0][0].strings
    assert b"txtvers=1" in old and not any(s.startswith((b"alt=", b"lvl=")) for s in old)
    plain_txt = dns_env.query(instance_name("floor-plain", APEX), "TXT").answer[0][0].strings
    assert not any(s.startswith((b"alt=", b"lvl=")) for s in plain_txt)
    assert parse_instance("floor-plain", dns_env.query(instance_name("floor-plain", APEX), "SRV").answer[0][0],
                          list(plain_txt)).level_hint is None  # fmt: skip


def test_a_malformed_level_hint_is_refused_by_the_renderer(tmp_path):
    import dataclasses

    pub = ZonePublisher(tmp_path, make_settings())
    bad = service("floor-bad")
    bad = PublishedService(
        dataclasses.replace(bad.instance, level_hint=dnssd.LevelHint(280.0, 287.0, "wgs84-ellipsoid", 'g"x', 0, 1)),
        bad.cells,
    )
    result = pub.publish(PublishedSet(APEX, 1, (bad, service("floor-ok"))))
    assert [sid for sid, _why in result.skipped] == ["floor-bad"]
    assert "level hint" in result.skipped[0][1]
