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
with NSD and Knot"), each a named rule in `intended()` below; anything else fails the test with
the question and the three answers.
"""

from __future__ import annotations

import random
import socket
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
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

from openflame.dns.coredns import CoreDnsServer, CorefileOptions, free_port
from openflame.dns.keys import generate_key
from openflame.dns.zones import ZonePublisher
from openflame.protocol import geocell
from openflame.protocol.dnssd import ServiceInstance, browse_name
from openflame.protocol.publication import PublishedService, PublishedSet

from . import authservers
from .conftest import APEX, make_settings
from .test_dnssec_unbound import Resolver

SERVERS = ("ofzones", "nsd", "knot")
LEGACY = f"_openflame._tcp.{APEX}"  # the version-1 zone
MODES = ("tcp", "udp", "udp512", "udp1232", "udp4096")


def services(n: int, rng: random.Random) -> tuple[PublishedService, ...]:
    out = []
    for i in range(n):
        lat, lon = rng.uniform(-50, 60), rng.uniform(-170, 170)
        if i % 9 == 0:  # some in the delegated areas (their PTRs are the other registry's)
            lat, lon = (38.97, -77.0) if i % 2 else (-40.0 + rng.uniform(-3, 3), 100.0 + rng.uniform(-3, 3))
        cells = tuple(sorted({geocell.encode(lat + a, lon, 7) for a in (0, 0.0009)}))
        sid = f"svc-{i}"
        inst = ServiceInstance(
            sid, f"node{i}.example.com", 443, f"https://reg.example.org/v1/manifests/{sid}", "ab" * 32, 1
        )
        out.append(PublishedService(inst, cells))
    crowd = out[1].cells  # a crowded cell: a PTR answer too large for 512 bytes
    out += [
        PublishedService(
            ServiceInstance(
                f"crowd-{i}", f"c{i}.example.com", 443, f"https://reg.example.org/v1/manifests/crowd-{i}", "cd" * 32, 1
            ),
            crowd,
        )
        for i in range(30)
    ]
    return tuple(out)


@dataclass
class ZoneSet:
    signed: bool
    zone_dir: Path
    origins: list[str]
    ports: dict[str, int]
    owners: dict[dns.name.Name, set[int]]  # owner -> types, from the zone files
    key: object | None
    big: list[str]  # PTR names of a crowded cell: answers over 512 bytes, signed or not


def settings(signed: bool):
    delegations = [
        {
            "prefix": "9",
            "nameservers": [
                {"name": f"ns-9.{APEX}", "addresses": ["192.0.2.9", "2001:db8::9"]},
                {"name": "ns.other.example"},
            ],
        },
        {"prefix": "dr5x", "nameservers": [{"name": "ns1.campus.example.edu"}, {"name": "ns2.campus.example.edu"}]},
    ]
    if signed:
        delegations[1]["ds"] = ["12345 15 2 " + "6f" * 32]
    return make_settings(shard_chars=1, delegations=delegations)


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


@dataclass(frozen=True)
class Question:
    name: str  # presentation, as sent (case kept)
    rdtype: str
    do: bool
    mode: str
    kind: str


def mixed_case(name: str, rng: random.Random) -> str:
    return "".join(c.upper() if c.isalpha() and rng.random() < 0.5 else c for c in name)


def questions(zs: ZoneSet, n_owners: int = 120) -> list[Question]:
    rng = random.Random(11)
    apex = dns.name.from_text(APEX)
    owners = sorted(zs.owners)
    picked = rng.sample(owners, min(n_owners, len(owners)))
    base: list[tuple[str, str, str]] = []
    for o in picked:
        t = o.to_text()
        types = sorted(zs.owners[o])
        base.append((t, dns.rdatatype.to_text(rng.choice(types)), "positive"))
        base.append((t, rng.choice(["A", "AAAA", "MX", "HINFO", "CNAME", "TXT", "SRV", "PTR"]), "other-type"))
        base.append(("zz" + str(rng.randint(0, 99)) + "." + t, "A", "below"))
        if len(o) > len(apex) + 1:
            parent = o.parent()
            kind = "ent" if parent not in zs.owners else "parent"
            base.append((parent.to_text(), "PTR", kind))
            sib = dns.name.Name((o.labels[0] + b"-", *o.labels[1:]))
            base.append((sib.to_text(), "PTR", "beside"))
        if rng.random() < 0.3:
            base.append((mixed_case(t, rng), dns.rdatatype.to_text(rng.choice(types)), "mixed-case"))
        if rng.random() < 0.15:
            base.append((t, "ANY", "any"))
    for origin in zs.origins:
        for t in ("SOA", "NS", "DNSKEY", "DS", "ANY", "NSEC"):
            base.append((origin + ".", t, "apex-types"))
    escaped = [
        f"\\255.d.{APEX}.",
        f"\\000.{APEX}.",
        f"\\255.{APEX}.",
        f"a\\.b.r.{APEX}.",
        f"\\032x.5.r.d.{APEX}.",
        f"_openflame._tcp.\\200.u.r.{APEX}.",
        f"\\127.r.{APEX}.",
        f"z\\255.{APEX}.",
        f"~.{APEX}.",
        f"\\(.d.{APEX}.",
    ]
    base += [(e, t, "escaped") for e in escaped for t in ("A", "PTR")]
    base += [
        (f"9.{APEX}.", "NS", "delegation"),
        (f"9.{APEX}.", "DS", "delegation"),
        (f"9.{APEX}.", "A", "delegation"),
        (f"x.y.9.{APEX}.", "PTR", "delegation"),
        (f"_openflame._tcp.q.8.9.{APEX}.", "PTR", "delegation"),
        (f"x.5.r.d.{APEX}.", "TXT", "delegation"),
        (f"x.r.5.r.d.{APEX}.", "DS", "delegation"),
        (f"_openflame._tcp.g.x.5.r.d.{APEX}.", "PTR", "delegation"),
        (f"x.5.r.d.{APEX}.", "DS", "delegation"),
        (f"x.5.r.d.{APEX}.", "NS", "delegation"),
        (f"ns-9.{APEX}.", "A", "glue-name"),
        (f"ns-9.{APEX}.", "AAAA", "glue-name"),
        (f"NS1.{APEX.upper()}.", "A", "mixed-case"),
        ("example.org.", "SOA", "outside"),
        ("other.test.", "A", "outside"),
        (".", "NS", "outside"),
    ]
    out = [Question(name, "PTR", do, mode, "big") for name in zs.big for do in (False, True) for mode in MODES]
    for name, rdtype, kind in base:
        for do in (False, True):
            out.append(Question(name, rdtype, do, "tcp", kind))
            out.append(Question(name, rdtype, do, rng.choice(MODES[1:]), kind))
    return out


def make(q: Question) -> dns.message.Message:
    if q.mode == "udp":
        m = dns.message.make_query(q.name, q.rdtype, use_edns=False)
    else:
        size = 4096 if q.mode == "tcp" else int(q.mode[3:])
        m = dns.message.make_query(q.name, q.rdtype, use_edns=0, payload=size, want_dnssec=q.do)
    m.flags &= ~dns.flags.RD
    if q.do and q.mode != "udp":
        m.flags |= dns.flags.CD  # CD set on half of the questions: an authoritative answer clears it
    return m


def ask(port: int, q: Question) -> dns.message.Message | str:
    m = make(q)
    try:
        if q.mode == "tcp":
            return dns.query.tcp(m, "127.0.0.1", port=port, timeout=3)
        return dns.query.udp(m, "127.0.0.1", port=port, timeout=3, ignore_trailing=True)
    except dns.exception.Timeout:
        return "timeout"


# -- malformed queries (raw wire) ---------------------------------------------------------------


def raw_queries() -> list[tuple[str, bytes]]:
    def header(qd: int, an: int = 0, ns: int = 0, ar: int = 0, flags: int = 0) -> bytes:
        return struct.pack(">HHHHHH", 0x4242, flags, qd, an, ns, ar)

    qname = dns.name.from_text(APEX).to_wire()
    question = qname + struct.pack(">HH", 6, 1)
    opt = b"\x00" + struct.pack(">HHIH", 41, 1232, 0, 0)
    opt_do = b"\x00" + struct.pack(">HHIH", 41, 1232, 0x8000, 0)
    soa_rr = qname + struct.pack(">HHIH", 6, 1, 60, 0)
    return [
        ("two OPT records", header(1, ar=2) + question + opt + opt_do),
        ("two questions", header(2) + question + question),
        ("an answer record in a query", header(1, an=1) + question + soa_rr),
        ("EDNS version 1", header(1, ar=1) + question + b"\x00" + struct.pack(">HHIH", 41, 1232, 0x00010000, 0)),
        ("opcode 5 (UPDATE)", header(1, flags=5 << 11) + question),
        ("opcode 3 (unassigned)", header(1, flags=3 << 11) + question),
        ("class CH", header(1) + qname + struct.pack(">HH", 16, 3)),
        ("class ANY", header(1) + qname + struct.pack(">HH", 6, 255)),
        ("a QR=1 message", header(1, flags=0x8000) + question),
        ("a header that claims a question and has none", header(1)),
        ("a truncated question", header(1) + qname[:5]),
    ]


#: Malformed queries that ofzones answers differently on purpose (docs/dns.md's table): both are
#: answered by CoreDNS's server before any plugin sees them.
MALFORMED_INTENDED = {
    "class ANY": "REFUSED",  # CoreDNS refuses every class but IN (NSD and Knot answer IN's data)
    "a header that claims a question and has none": "SERVFAIL",  # core/dnsserver/server.go
}


def ask_raw(port: int, wire: bytes) -> dns.message.Message | str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(1.5)
        s.sendto(wire, ("127.0.0.1", port))
        try:
            data, _ = s.recvfrom(65535)
        except TimeoutError:
            return "no answer"
    for question_only in (False, True):  # the whole answer (an OPT's extended rcode), else the header
        try:
            return dns.message.from_wire(data, ignore_trailing=True, question_only=question_only)
        except Exception:  # an unparseable answer is a result to compare
            continue
    return "unparseable"


# -- comparing ---------------------------------------------------------------------------------


def rrsets(section) -> frozenset:
    out = set()
    for rrs in section:
        for rd in rrs:
            out.add((rrs.name.to_text().lower(), rrs.ttl, dns.rdatatype.to_text(rrs.rdtype), rd.to_text().lower()))
    return frozenset(out)


FLAG_NAMES = ("QR", "AA", "TC", "RD", "RA", "AD", "CD")


def shape(r: dns.message.Message | str) -> dict:
    if isinstance(r, str):
        return {"result": r}
    flags = {f for f in FLAG_NAMES if r.flags & getattr(dns.flags, f)}
    out = {
        "rcode": dns.rcode.to_text(r.rcode()),
        "flags": frozenset(flags),
        "edns": r.edns,
        "do": bool(r.ednsflags & dns.flags.DO) if r.edns >= 0 else None,
    }
    if "TC" not in flags:
        out |= {"answer": rrsets(r.answer), "authority": rrsets(r.authority), "additional": rrsets(r.additional)}
    return out


def intended(q: Question, got: dict[str, dict], other: str) -> str | None:
    """The row of docs/dns.md's table that allows ofzones' answer to differ from ``other``'s, or
    None."""
    a, b = got["ofzones"], got[other]
    if q.rdtype == "RRSIG" and other == "knot" and a == got["nsd"]:
        # Knot answers QTYPE RRSIG with the signatures of one type; NSD and ofzones with all.
        return "RRSIG: every signature at the name, as NSD"
    diff = {k for k in set(a) | set(b) if a.get(k) != b.get(k)}
    if q.kind == "outside" and a.get("rcode") == b.get("rcode") == "REFUSED" and diff == {"flags"}:
        if a["flags"] - b["flags"] == {"CD"}:  # answered by CoreDNS's server, before any plugin
            return "REFUSED outside the zones: CoreDNS copies CD"
    third = "knot" if other == "nsd" else "nsd"
    if "TC" in b.get("flags", ()) and "TC" not in a.get("flags", ()) and a["rcode"] == b["rcode"]:
        # ofzones compresses every name it can (RFC 1035 §4.1.4), Knot only towards names it
        # has written as owners, so a large answer fits a size where Knot's does not
        # (test_answers_are_no_larger_than_nsds_and_knots measures it).
        if a["flags"] | {"TC"} == b["flags"] and got[third].get("flags", b["flags"]) in (a["flags"], b["flags"]):
            return "fits where the other server truncates: every name compressed"
    if q.mode.startswith("udp") and diff == {"additional"} and a == got[third]:
        # What optional additional records fit a small size: the other server's choice.
        return "additional section cut at a small size: as the other server"
    if q.rdtype == "ANY" and other == "nsd" and a.get("rcode") == b.get("rcode") == "NOERROR":
        # RFC 8482 §4.1: one RRset. NSD takes the first of its zone file, ofzones (as Knot) the
        # lowest type; both one RRset, with its RRSIGs, of the name.
        types_a = {t for (_, _, t, _) in a.get("answer", ()) if t != "RRSIG"}
        types_b = {t for (_, _, t, _) in b.get("answer", ()) if t != "RRSIG"}
        if len(types_a) == len(types_b) == 1 and a["flags"] == b["flags"]:
            return "ANY: one RRset, chosen differently"
    return None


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
    stubs = "".join(
        f'stub-zone:\n    name: "{o}"\n    stub-addr: 127.0.0.1@{zoneset.ports["ofzones"]}\n' for o in zoneset.origins
    )
    conf = tmp_path / "unbound.conf"
    conf.write_text(
        f"""server:
    interface: 127.0.0.1
    port: {uport}
    do-ip6: no
    chroot: ""
    username: ""
    directory: "{tmp_path}"
    pidfile: ""
    use-syslog: no
    logfile: "{tmp_path / "unbound.log"}"
    verbosity: 1
    val-log-level: 2
    do-not-query-localhost: no
    module-config: "validator iterator"
    trust-anchor: "{APEX}. IN DS {zoneset.key.ds(APEX).to_text()}"
    qname-minimisation: yes
    val-bogus-ttl: 1
{stubs}"""
    )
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
