"""ofzones answers as NSD and Knot do: the same zone files, thousands of questions, every answer
compared; every signed answer validated by unbound.

The publisher writes two zone sets, signed and unsigned, with both kinds of delegation the
settings allow (a first character delegated from the apex to a name server under the apex, a
longer prefix delegated from its shard with a DS). Each set is served by ofzones (our CoreDNS
build), NSD and Knot (Debian's packages, tests/dns/authservers.py), all on loopback. The questions
(generated from the zone files' owners and types, with a fixed seed): positive answers, NODATA,
NXDOMAIN below existing names and beside them, empty non-terminals, names under the delegations,
their NS and DS, the shards' DS (answered by the apex), DNSKEY, ANY, mixed case, names with
escaped bytes (\\000, \\255, an escaped dot), names outside the zones, each with DO on and off, over
TCP and over UDP without EDNS and with EDNS sizes 512, 1232 and 4096; and malformed queries (two
OPT records, two questions, an answer section, a wrong EDNS version, an unknown opcode, a CHAOS
class).

Compared: the rcode, the header flags, the EDNS presence and DO bit, and the answer, authority and
additional sections as sets of records with their TTLs (names lowercased: all three servers may
compress towards the question's case). A truncated answer is compared on its rcode and flags
only. The differences allowed are exactly the rows of the table in docs/dns.md ("Answers compared
with NSD and Knot"), each a named rule in `intended()` (tests/dns/differential.py); anything else fails the test with
the question and the three answers.
"""

from __future__ import annotations

import random
import socket
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import dns.edns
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
from openflame.dns.coredns import CoreDnsServer, CorefileOptions
from openflame.dns.keys import generate_key
from openflame.dns.zones import ZonePublisher
from openflame.protocol.dnssd import browse_name
from openflame.protocol.publication import PublishedSet

from . import authservers
from .conftest import APEX
from .differential import (
    LEGACY,
    MALFORMED_INTENDED,
    SERVERS,
    ZoneSet,
    ask,
    ask_raw,
    intended,
    questions,
    raw_queries,
    services,
    settings,
    shape,
)
from .helpers import Resolver, unbound_conf


@pytest.fixture(scope="module", params=["signed", "unsigned"])
def zoneset(request, coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ZoneSet]:
    missing = authservers.available()
    if missing:  # fail loudly: a skip would hide that the comparison did not run
        pytest.fail(f"{', '.join(missing)} not installed (deploy/dev-setup.sh installs nsd and knot)")
    signed = request.param == "signed"
    base = tmp_path_factory.mktemp(f"diff-{request.param}")
    key = generate_key(base / "keys", APEX) if signed else None
    pub = ZonePublisher(base / "zones", settings(signed), [key] if key else [])
    published = services(80, random.Random(3))
    pub.publish(PublishedSet(APEX, 1, published))
    big = [browse_name(c, APEX) + "." for c in published[-1].cells]
    origins = pub.origins()
    ports = {s: free_port() for s in SERVERS}
    procs = []
    try:
        opts = CorefileOptions(base / "zones", origins, ports["ofzones"], reload="0s")
        procs.append(CoreDnsServer(opts, binary=coredns_binary, workdir=base / "coredns").start())
        procs.append(authservers.nsd(base / "zones", origins, ports["nsd"], base / "nsd").start())
        procs.append(authservers.knot(base / "zones", origins, ports["knot"], base / "knot").start())
        owners: dict[dns.name.Name, set[int]] = {}
        for origin in origins:
            z = dns.zone.from_file(str(base / "zones" / f"db.{origin}"), origin, relativize=False, check_origin=False)
            for name, node in z.nodes.items():
                owners.setdefault(name, set()).update(rds.rdtype for rds in node.rdatasets)
        yield ZoneSet(signed, base / "zones", origins, ports, owners, key, big)
    finally:
        for p in procs:
            p.stop()


# -- questions ------------------------------------------------------------------------------------


def test_ofzones_answers_as_nsd_and_knot(zoneset: ZoneSet):
    qs = questions(zoneset)
    assert len(qs) > 1500
    diffs, allowed, agree_others = [], Counter(), 0
    kinds = Counter()
    for q in qs:
        got = {s: shape(ask(zoneset.ports[s], q)) for s in SERVERS}
        kinds[(q.kind, got["knot"].get("rcode"), "TC" in got["knot"].get("flags", ()))] += 1
        if got["nsd"] == got["knot"]:
            agree_others += 1
        for other in ("nsd", "knot"):
            if got["ofzones"] != got[other]:
                rule = intended(q, got, other)
                if rule:
                    allowed[rule] += 1
                else:
                    diffs.append((q, other, got["ofzones"], got[other]))
    groups = Counter(
        (q.kind, q.rdtype, q.mode, other, tuple(k for k in a if a.get(k) != b.get(k))) for q, other, a, b in diffs
    )
    for g, n in groups.most_common(40):
        print("differs:", n, g)
    shown = set()
    for q, other, a, b in diffs:
        g = (q.kind, q.rdtype, other)
        if g in shown or len(shown) > 12:
            continue
        shown.add(g)
        keys = [k for k in set(a) | set(b) if a.get(k) != b.get(k)]
        print(f"\n{q}\n  ofzones: {[(k, a.get(k)) for k in keys]}\n  {other}: {[(k, b.get(k)) for k in keys]}")
    print(f"\n{len(qs)} questions; NSD and Knot agree on {agree_others}; allowed: {dict(allowed)}")
    print("kinds (kind, rcode, TC):", sorted(kinds.items()))
    assert not diffs, f"{len(diffs)} answers differ outside docs/dns.md's table (first ones printed)"
    # The questions reached what they are for: every kind of answer was seen.
    rcodes = {(k, r) for (k, r, _tc) in kinds}
    assert {("positive", "NOERROR"), ("below", "NXDOMAIN"), ("escaped", "NXDOMAIN"), ("outside", "REFUSED")} <= rcodes
    assert any(tc for (_k, _r, tc) in kinds), "no question was large enough to be truncated"


def tcp_wire(port: int, q: dns.message.Message) -> bytes:
    wire = q.to_wire()
    with socket.create_connection(("127.0.0.1", port), timeout=3) as s:
        s.sendall(struct.pack(">H", len(wire)) + wire)
        buf = b""
        while len(buf) < 2 or len(buf) < 2 + struct.unpack(">H", buf[:2])[0]:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return buf[2:]


def test_answers_are_no_larger_than_nsds_and_knots(zoneset: ZoneSet):
    """Name compression: the same answer in no more bytes than NSD and Knot use (over TCP, so
    nothing is left out), for the largest answers of the zones and a sample of the others."""
    names = [*zoneset.big, f"{APEX}."]
    rng = random.Random(5)
    names += [n.to_text() for n in rng.sample(sorted(zoneset.owners), 40)]
    worse, sizes = [], {s: 0 for s in SERVERS}
    for name in names:
        for do in (False, True):
            q = dns.message.make_query(
                name, "PTR" if "_openflame._tcp." in name else "NS", want_dnssec=do, use_edns=0, payload=4096
            )
            got = {s: tcp_wire(zoneset.ports[s], q) for s in SERVERS}
            for s, w in got.items():
                sizes[s] += len(w)
            if len(got["ofzones"]) > min(len(got["nsd"]), len(got["knot"])):
                worse.append((name, do, {s: len(w) for s, w in got.items()}))
    print("answer bytes in all:", sizes)
    assert not worse, worse[:10]


def test_malformed_queries_get_what_nsd_and_knot_answer(zoneset: ZoneSet):
    diffs = []
    for label, wire in raw_queries():
        got = {s: ask_raw(zoneset.ports[s], wire) for s in SERVERS}
        rc = {s: (dns.rcode.to_text(r.rcode()) if isinstance(r, dns.message.Message) else r) for s, r in got.items()}
        print(label, rc)
        if rc["ofzones"] not in (rc["nsd"], rc["knot"]) and MALFORMED_INTENDED.get(label) != rc["ofzones"]:
            diffs.append((label, rc))
    assert not diffs, diffs


def test_every_signed_answer_validates_through_unbound(zoneset: ZoneSet, tmp_path: Path):
    if not zoneset.signed:
        pytest.skip("the unsigned zones have nothing to validate (the signed set's run does)")
    uport = free_port()
    # Every zone is a stub at ofzones: the zones' NS (ns1 at 127.0.0.1, port 53) is not where
    # this test's ofzones listens, so unbound must not follow the delegations to it.
    stubs = dict.fromkeys(zoneset.origins, zoneset.ports["ofzones"])
    conf = unbound_conf(tmp_path / "unbound.conf", uport, zoneset.key.ds(APEX).to_text(), stubs)
    resolver = Resolver(conf, uport).start()
    bogus, checked = [], 0
    try:
        seen = set()
        for q in questions(zoneset):
            key = (q.name.lower(), q.rdtype)
            # ANY and RRSIG answers are not validated by resolvers (RFC 4035 §5: RRSIG is no RRset).
            # The apex's DS is the parent's (here the trust anchor): unbound cannot find it.
            apex_ds = key == (APEX + ".", "DS")
            if q.kind in ("outside", "delegation") or q.rdtype in ("ANY", "RRSIG") or apex_ds or key in seen:
                continue
            seen.add(key)
            try:
                r = resolver.ask(q.name, q.rdtype)
            except (dns.exception.Timeout, OSError) as e:
                bogus.append((q.name, q.rdtype, f"no answer: {e!r}", False))
                continue
            checked += 1
            rcode = dns.rcode.to_text(r.rcode())
            # The version-1 zone is unsigned on purpose (docs/dns.md, DNSSEC): insecure, not bogus.
            legacy = dns.name.from_text(q.name).is_subdomain(dns.name.from_text(LEGACY))
            if rcode not in ("NOERROR", "NXDOMAIN") or not (legacy or r.flags & dns.flags.AD):
                bogus.append((q.name, q.rdtype, rcode, bool(r.flags & dns.flags.AD)))
    finally:
        resolver.stop()
    log = (tmp_path / "unbound.log").read_text(errors="replace")
    print(f"{checked} names validated; not secure: {bogus[:20]}")
    assert checked > 500
    assert not bogus, f"{len(bogus)} answers not validated as secure: {bogus[:20]}\n{log[-3000:]}"
