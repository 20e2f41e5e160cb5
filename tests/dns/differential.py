"""The comparison of ofzones with NSD and Knot (tests/dns/test_differential.py, and the
secondaries' test tests/dns/test_secondary.py): the services published, the zone set served by
the three, the questions asked, how an answer is reduced to what is compared (``shape``), and the
differences allowed (``intended``: the rows of docs/dns.md's "Answers compared with NSD and Knot")."""

from __future__ import annotations

import random
import socket
import struct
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

from openflame.protocol import geocell
from openflame.protocol.dnssd import ServiceInstance
from openflame.protocol.publication import PublishedService

from .conftest import APEX, make_settings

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
