"""The ofzones backend (gobuild/plugin/ofzones) answers as CoreDNS's file plugin does.

Both backends serve the same signed zones (with delegations: a first character delegated from the
apex with an address under it, and a longer prefix from its shard with a DS), side by side, and
every question a client, a resolver or an attacker sends is asked of both, with and without the
DNSSEC OK bit: populated and empty cells, empty non-terminals, instance records, other types at
existing names, the apex's and shards' SOA, NS, DNSKEY, a shard's DS (answered by the apex), names
under both delegations and their DS, mixed case, names outside the apex. The rcode, the AA flag,
the answer and the proof records (SOA, NSEC and their RRSIGs) must be the same; the file plugin
also puts the apex NS in the authority section of positive answers, which ofzones leaves out
(minimal responses), so authority NS is compared only for referrals.
"""

from __future__ import annotations

import random
import time
from collections.abc import Iterator
from pathlib import Path

import dns.flags
import dns.message
import dns.name
import dns.query
import dns.rcode
import dns.rdatatype
import pytest

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsServer, CorefileOptions, render_corefile
from openflame.dns.keys import generate_key
from openflame.dns.zones import ZonePublisher
from openflame.protocol import geocell
from openflame.protocol.dnssd import ServiceInstance, browse_name
from openflame.protocol.publication import PublishedService, PublishedSet

from .conftest import APEX, make_settings


def service(i: int, rng: random.Random) -> PublishedService:
    lat, lon = rng.uniform(-50, 60), rng.uniform(-170, 170)
    if i % 10 == 0:  # some in the delegated areas: their PTRs belong to the other registry
        lat, lon = (-40.0 + rng.uniform(-3, 3), 100.0 + rng.uniform(-3, 3)) if i % 20 else (38.97, -77.0)
    cells = tuple(sorted({geocell.encode(lat + a, lon + b, 7) for a in (0, 0.0009) for b in (0, 0.0012)}))
    sid = f"svc-{i}"
    inst = ServiceInstance(
        sid, f"node{i}.example.com", 443, f"https://reg.example.org/v1/manifests/{sid}", "ab" * 32, 1
    )
    return PublishedService(inst, cells)


@pytest.fixture(scope="module")
def pair(coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[int, int, ZonePublisher]]:
    base = tmp_path_factory.mktemp("ofzones")
    key = generate_key(base / "keys", APEX)
    settings = make_settings(
        delegations=[
            {"prefix": "dr5x", "nameservers": [{"name": "ns1.campus.example.edu"}], "ds": ["12345 15 2 " + "6f" * 32]},
            {"prefix": "9", "nameservers": [{"name": f"ns-9.{APEX}", "addresses": ["192.0.2.9"]}]},
        ]
    )
    rng = random.Random(5)
    pub = ZonePublisher(base / "zones", settings, [key])
    services = [service(i, rng) for i in range(400)]
    crowd = services[1].cells  # 15 more services on one building: a PTR answer of over 512 bytes
    services += [PublishedService(service(500 + i, rng).instance, crowd) for i in range(15)]
    pub.publish(PublishedSet(APEX, 1, tuple(services)))
    servers = []
    for backend in ("file", "ofzones"):
        opts = CorefileOptions(base / "zones", pub.origins(), free_port(), reload="200ms", backend=backend)
        servers.append(CoreDnsServer(opts, binary=coredns_binary, workdir=base / f"run-{backend}").start())
    try:
        yield servers[0].opts.port, servers[1].opts.port, pub
    finally:
        for s in servers:
            s.stop()


def ask(port: int, name: str, rdtype: str, do: bool) -> dns.message.Message:
    q = dns.message.make_query(name, rdtype, want_dnssec=do, use_edns=0, payload=4096)
    q.flags &= ~dns.flags.RD
    return dns.query.tcp(q, "127.0.0.1", port=port, timeout=3)


def shape(r: dns.message.Message) -> dict:
    def rrsets(section, keep=lambda rrs: True):
        return sorted(
            (
                rrs.name.to_text().lower(),
                dns.rdatatype.to_text(rrs.rdtype),
                dns.rdatatype.to_text(rrs.covers),
                *tuple(sorted(rd.to_text().lower() for rd in rrs)),
            )
            for rrs in section
            if keep(rrs)
        )

    referral = not r.answer and any(rrs.rdtype == dns.rdatatype.NS for rrs in r.authority)
    proof = {dns.rdatatype.SOA, dns.rdatatype.NSEC, dns.rdatatype.DS}
    if referral:  # ofzones proves an unsigned delegation's missing DS (NSEC); the file plugin does not
        proof = {dns.rdatatype.NS, dns.rdatatype.DS}
    if r.rcode() == dns.rcode.NXDOMAIN:
        proof.discard(dns.rdatatype.NSEC)  # checked by nxdomain_proven (the file plugin's differ)
    auth = rrsets(r.authority, lambda rrs: (rrs.covers if rrs.rdtype == 46 else rrs.rdtype) in proof)
    return {
        "rcode": dns.rcode.to_text(r.rcode()),
        "aa": bool(r.flags & dns.flags.AA),
        "answer": rrsets(r.answer),
        "authority": auth,
        # Glue under the cut; the sibling glue that ofzones sends as NSD and Knot do (the file
        # plugin sends none) is compared with those in tests/dns/test_differential.py.
        "glue": rrsets(
            r.additional,
            lambda rrs: rrs.rdtype in (dns.rdatatype.A, dns.rdatatype.AAAA)
            and (not referral or rrs.name.is_subdomain(r.authority[0].name)),
        ),
    }


def covers(owner: dns.name.Name, nxt: dns.name.Name, name: dns.name.Name) -> bool:
    """The NSEC owner -> next proves ``name`` absent (canonical order, the last NSEC wrapping)."""
    return owner < name < nxt or (nxt <= owner and (name > owner or name < nxt))


def nxdomain_proven(r: dns.message.Message, qname: str) -> bool:
    """RFC 4035 §5.4: an NSEC covers qname, and one covers the wildcard at the closest encloser
    (the longest ancestor of qname shared with the covering NSEC's owner or next name)."""
    q = dns.name.from_text(qname)
    nsecs = [(rrs.name, rd.next) for rrs in r.authority if rrs.rdtype == dns.rdatatype.NSEC for rd in rrs]
    cover = [(o, n) for o, n in nsecs if covers(o, n, q)]
    if not cover:
        return False
    o, n = cover[0]
    ce = max(
        (q.fullcompare(o)[2], q.fullcompare(n)[2]),
    )
    closest = dns.name.Name(q.labels[len(q.labels) - ce :])
    wild = dns.name.Name((b"*", *closest.labels))
    return any(covers(o, n, wild) for o, n in nsecs)


def delegation_proven(r: dns.message.Message) -> bool:
    """A signed referral carries the cut's DS or the NSEC proving it has none (RFC 4035 §3.1.4)."""
    ns = [rrs for rrs in r.authority if rrs.rdtype == dns.rdatatype.NS]
    if not ns:
        return True  # not a referral
    cut = ns[0].name
    if any(rrs.rdtype == dns.rdatatype.DS and rrs.name == cut for rrs in r.authority):
        return True
    return any(
        rrs.rdtype == dns.rdatatype.NSEC
        and rrs.name == cut
        and not any(" ds " in f" {rd.to_text().lower()} " for rd in rrs)
        for rrs in r.authority
    )


def questions(pub: ZonePublisher) -> list[tuple[str, str]]:
    rng = random.Random(9)
    qs: list[tuple[str, str]] = []
    entries = list(pub._entries.values())
    for e in rng.sample(entries, 40):
        qs += [(e.target + ".", "SRV"), (e.target + ".", "TXT"), (e.target + ".", "A")]
    for e in rng.sample(entries, 60):
        cell = rng.choice(e.svc.cells)
        qs += [(browse_name(cell, APEX) + ".", "PTR"), (browse_name(cell[:5], APEX) + ".", "PTR")]
        # empty non-terminals above a cell's PTR name, and a name below one
        name = browse_name(cell, APEX)
        qs += [(name.split(".", 1)[1] + ".", "PTR"), (name.split(".", 2)[2] + ".", "A"), ("x." + name + ".", "PTR")]
    for _ in range(60):
        cell = geocell.encode(rng.uniform(-60, 70), rng.uniform(-180, 179), 7)
        qs.append((browse_name(cell, APEX) + ".", "PTR"))
    for origin in [*pub.origins()[:: max(1, len(pub.origins()) // 25)], APEX]:
        qs += [(origin + ".", t) for t in ("SOA", "NS", "DNSKEY", "DS", "TXT")]
    qs += [
        (browse_name("dr5xg", APEX) + ".", "PTR"),  # under the delegated dr5x
        ("x.r.d." + APEX + ".", "A"),
        (f"x.5.r.d.{APEX}.", "TXT"),
        (f"{browse_name('9q8y', APEX)}.", "PTR"),  # under the delegated 9
        (f"9.{APEX}.", "DS"),
        (f"9.{APEX}.", "NS"),
        (f"ns-9.{APEX}.", "A"),
        (f"ns1.{APEX}.", "A"),
        (f"ns1.{APEX}.", "AAAA"),
        ("NS1.VPS.Example.ORG.", "A"),
        (f"nothing.{APEX}.", "A"),
        # ANY: one RRset (RFC 8482), as Knot; the file plugin sends all (test_differential.py).
        ("example.org.", "SOA"),
        ("other.test.", "A"),
    ]
    return qs


def test_ofzones_answers_as_the_file_plugin_does(pair):
    file_port, of_port, pub = pair
    qs = questions(pub)
    assert len(qs) > 500
    diffs = []
    kinds = set()
    file_unproven = 0
    for name, rdtype in qs:
        for do in (False, True):
            a, b = shape(ask(file_port, name, rdtype, do)), shape(ask(of_port, name, rdtype, do))
            kinds.add((a["rcode"], a["aa"], bool(a["answer"])))
            if a != b:
                diffs.append((name, rdtype, do, a, b))
            elif (
                do and b["rcode"] == "NOERROR" and not b["aa"] and not delegation_proven(ask(of_port, name, rdtype, do))
            ):
                diffs.append((name, rdtype, do, "referral without DS or NSEC", b))
            elif do and b["rcode"] == "NXDOMAIN":
                if not nxdomain_proven(ask(of_port, name, rdtype, do), name):
                    diffs.append((name, rdtype, do, "NXDOMAIN not proven by ofzones", b))
                file_unproven += not nxdomain_proven(ask(file_port, name, rdtype, do), name)
    assert not diffs, "\n".join(f"{n} {t} do={d}\n file:    {a}\n ofzones: {b}" for n, t, d, a, b in diffs[:5])
    # The questions reached every kind of answer: positive, NODATA, NXDOMAIN, referral, refused.
    assert {
        ("NOERROR", True, True),
        ("NOERROR", True, False),
        ("NXDOMAIN", True, False),
        ("NOERROR", False, False),
    } <= kinds
    assert any(k[0] == "REFUSED" for k in kinds)
    print(f"NXDOMAIN answers of the file plugin without a valid wildcard proof: {file_unproven}")


def test_a_delegations_ds_comes_signed_from_the_zone_that_holds_the_cut(pair):
    """DS at dr5x (cut in shard r.d): ofzones answers it from r.d, signed there. CoreDNS routes
    such a DS query to the apex block (core/dnsserver/server.go: "this will probably misroute DS
    queries to a possibly grand parent"), whose file plugin sends a referral to r.d instead."""
    file_port, of_port, _ = pair
    r = ask(of_port, f"x.5.r.d.{APEX}.", "DS", True)
    assert r.rcode() == dns.rcode.NOERROR and r.flags & dns.flags.AA
    ds = [rrs for rrs in r.answer if rrs.rdtype == dns.rdatatype.DS]
    sigs = [rd for rrs in r.answer if rrs.rdtype == dns.rdatatype.RRSIG for rd in rrs]
    assert ds and ds[0][0].to_text().lower() == "12345 15 2 " + "6f" * 32
    assert sigs and sigs[0].signer.to_text() == f"r.d.{APEX}."
    assert not ask(file_port, f"x.5.r.d.{APEX}.", "DS", True).answer  # the referral described above


def test_ofzones_reloads_a_changed_zone_and_keeps_the_last_good_one(pair, tmp_path: Path):
    _, of_port, pub = pair
    rng = random.Random(77)
    svc = service(10_001, rng)
    pub.publish(PublishedSet(APEX, 2, (*(e.svc for e in pub._entries.values()), svc)))
    name = browse_name(svc.cells[0], APEX) + "."
    deadline = time.monotonic() + 5
    while ask(of_port, name, "PTR", False).rcode() != dns.rcode.NOERROR or not ask(of_port, name, "PTR", False).answer:
        assert time.monotonic() < deadline, "the new service's PTR was not served within 5 s"
        time.sleep(0.05)
    # A broken file (a hostile or half-edited one) keeps the version served before.
    shard = pub.zone_dir / f"db.{'.'.join(reversed(svc.cells[0][:2]))}.{APEX}"
    good = shard.read_text()
    shard.write_text(good.replace(" IN PTR ", " IN PTR ( ", 1))
    time.sleep(0.6)
    assert ask(of_port, name, "PTR", False).answer
    shard.write_text(good)


def test_the_ofzones_corefile_is_one_block_for_every_zone(tmp_path: Path):
    text = render_corefile(
        CorefileOptions(tmp_path, [APEX, f"r.d.{APEX}", f"5.9.{APEX}"], 5300, transfer_to=["192.0.2.1"])
    )
    assert text.count("{\n    import openflame") == 1
    assert f"ofzones {tmp_path.resolve()} {{" in text and "transfer {" in text
    file_text = render_corefile(CorefileOptions(tmp_path, [APEX, f"r.d.{APEX}"], 5300, backend="file"))
    assert file_text.count("    file ") == 2


def test_an_answer_too_large_for_udp_is_truncated_and_whole_over_tcp(pair):
    _, of_port, pub = pair
    name = browse_name(pub._entries["svc-1"].svc.cells[0], APEX) + "."
    full = ask(of_port, name, "PTR", True)
    targets = {rd.target for rrs in full.answer for rd in rrs if rrs.rdtype == dns.rdatatype.PTR}
    assert len(targets) >= 16 and len(full.to_wire()) > 512
    q = dns.message.make_query(name, "PTR")  # no EDNS: 512 bytes
    r = dns.query.udp(q, "127.0.0.1", port=of_port, timeout=3)
    assert r.flags & dns.flags.TC and not r.answer and r.id == q.id
    q = dns.message.make_query(name, "PTR", use_edns=0, payload=4096)
    r = dns.query.udp(q, "127.0.0.1", port=of_port, timeout=3)
    assert not r.flags & dns.flags.TC and {rd.target for rrs in r.answer for rd in rrs} == targets
    assert r.edns == 0 and r.payload == 1232  # the size ofzones advertises


def test_the_query_log_shows_the_rcode_sent(pair, coredns_binary: Path, tmp_path: Path):
    """`serve --log`: CoreDNS's log plugin reads the rcode of what ofzones wrote."""
    _, _, pub = pair
    opts = CorefileOptions(pub.zone_dir, pub.origins(), free_port(), reload="1s", log_queries=True)
    with CoreDnsServer(opts, binary=coredns_binary, workdir=tmp_path) as srv:
        missing = browse_name("u4pruyd", APEX) + "."
        assert ask(srv.opts.port, missing, "PTR", False).rcode() == dns.rcode.NXDOMAIN
        assert ask(srv.opts.port, f"{APEX}.", "SOA", False).rcode() == dns.rcode.NOERROR
        deadline = time.monotonic() + 5
        while missing not in srv.log_text() or f'"SOA IN {APEX}.' not in srv.log_text():
            assert time.monotonic() < deadline, srv.log_text()[-2000:]
            time.sleep(0.05)
    lines = srv.log_text().splitlines()
    assert any(missing in ln and " NXDOMAIN " in ln for ln in lines), lines[-5:]
    assert any(f'"SOA IN {APEX}.' in ln and " NOERROR " in ln for ln in lines), lines[-5:]


def test_zones_outside_the_apex_keep_a_file_block(tmp_path: Path):
    """An operator's own zone beside the registry's (the demo's organizations): not the
    publisher's, so served by the file plugin, in a block of its own."""
    text = render_corefile(CorefileOptions(tmp_path, [APEX, f"r.d.{APEX}", "lab.test"], 5300))
    assert text.count("    ofzones ") == 1 and text.count("    file ") == 1
    assert f"file {(tmp_path / 'db.lab.test').resolve()} lab.test {{" in text
