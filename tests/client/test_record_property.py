"""docs/security.md's finding 4 as a property: random and mutated TXT, SRV and PTR records against the
client's parser (``openflame.protocol.dnssd``) and against ``Discoverer.discover`` over a real DNS
server on loopback. The parser raises nothing but ``RecordError``; whatever one service's records
say, discovery returns, the other services are found, and the bad one is dropped with a reason.

Before the fix ``url=http://[/`` and ``ver=²`` raised a plain ``ValueError`` out of ``parse_txt``,
and ``discover()`` lost every service with it (the two ``@example`` cases below)."""

from __future__ import annotations

import asyncio
import tempfile
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import dns.name
import dns.rdata
import dns.rdataclass
import dns.rdatatype
import dns.rdtypes.ANY.TXT
import dns.rdtypes.IN.SRV
import pytest
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st

from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig
from openflame.client.discovery import Discoverer
from openflame.protocol import coverage, covering, dnssd
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.testbed.peers import DnsServer, HttpServer

from .helpers import APEX, LAT, LON, REG, room_polygon, service_manifest

DIGEST = "ab" * 32
URL = "https://registry.example.org/v1/manifests/lab-a"
GOOD_TXT = [b"txtvers=2", b"url=" + URL.encode(), b"sha256=" + DIGEST.encode(), b"ver=3"]
GOOD_SRV = "0 0 443 vps.robotics.example.edu."

#: Values that broke, or could break, a parser that trusts its input.
NASTY = [
    "",
    " ",
    "http://[/",
    "https://[::1",
    "https://x:99999/",
    "https://x:-1/",
    "https://x:port/",
    "²",
    "٣",
    "-1",
    "1e3",
    "0x10",
    "1" * 250,
    "\x00",
    "é",
    "https://",
    "ftp://x/y",
    "//x/y",
    "https://x/ y",
    "https://x/\x7f",
    "AB" * 32,
    "ab" * 31,
    "ab" * 33,
    "g" * 64,
    "3",
    "1",
    "2",
    "https://[fe80::1%25eth0]/",
]
KEYS = ["txtvers", "url", "sha256", "ver", "TXTVERS", "Url", "", "x", "sha256 "]


def _utf8(s: str) -> bytes:
    return s.encode("utf-8", "surrogatepass")


@st.composite
def mutated_txt(draw) -> list[bytes]:
    strings = list(GOOD_TXT)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["value", "key", "byte", "insert", "cut", "drop", "dup", "swap", "add"]))
        if not strings:
            strings.append(b"")
        i = draw(st.integers(0, len(strings) - 1))
        s = strings[i]
        if op == "value":
            key = s.partition(b"=")[0]
            strings[i] = key + b"=" + _utf8(draw(st.sampled_from(NASTY) | st.text(max_size=40)))
        elif op == "key":
            strings[i] = _utf8(draw(st.sampled_from(KEYS))) + b"=" + s.partition(b"=")[2]
        elif op == "byte" and s:
            j = draw(st.integers(0, len(s) - 1))
            strings[i] = s[:j] + bytes([draw(st.integers(0, 255))]) + s[j + 1 :]
        elif op == "insert":
            j = draw(st.integers(0, len(s)))
            strings[i] = s[:j] + draw(st.binary(min_size=1, max_size=8)) + s[j:]
        elif op == "cut":
            strings[i] = s[: draw(st.integers(0, len(s)))]
        elif op == "drop":
            del strings[i]
        elif op == "dup":
            strings.insert(0, strings[i])  # first occurrence wins: a duplicate in front overrides
        elif op == "swap":
            j = draw(st.integers(0, len(strings) - 1))
            strings[i], strings[j] = strings[j], strings[i]
        elif op == "add":
            strings.insert(
                draw(st.integers(0, len(strings))),
                _utf8(draw(st.sampled_from(KEYS))) + b"=" + _utf8(draw(st.sampled_from(NASTY))),
            )
    return [s[:255] for s in strings]  # what one TXT string can carry


random_txt = st.lists(st.binary(max_size=255), max_size=8) | st.lists(
    st.text(alphabet=st.sampled_from(list("=txtversurlsha256:/[]%.²é \x00h0123456789abcdef")), max_size=60).map(_utf8),
    max_size=8,
)
any_txt = mutated_txt() | random_txt

label_bytes = st.binary(min_size=1, max_size=63) | st.sampled_from(
    [b"vps", b"example", b"org", b"a b", b"evil;", b"x_y", b"-a", b"UPPER", b"\xc3\xa9", b"127", b"0", b"*", b"."]
)


@st.composite
def srv_rdata(draw) -> dns.rdata.Rdata:
    labels = draw(st.lists(label_bytes, max_size=5))
    try:
        target = dns.name.Name([*labels, b""])
    except dns.name.NameTooLong:
        assume(False)
    port = draw(st.integers(0, 65535) | st.sampled_from([0, 1, 443, 65535]))
    prio, weight = draw(st.integers(0, 65535)), draw(st.integers(0, 65535))
    return dns.rdtypes.IN.SRV.SRV(dns.rdataclass.IN, dns.rdatatype.SRV, prio, weight, port, target)


other_rdata = st.sampled_from(
    [
        dns.rdata.from_text("IN", "A", "127.0.0.1"),
        dns.rdata.from_text("IN", "TXT", '"0 0 443 vps.example.org."'),
        dns.rdata.from_text("IN", "PTR", "vps.example.org."),
    ]
)
srv_text = st.text(alphabet=st.sampled_from(list('0123456789 .-abz\\"();@$é')), max_size=40) | st.builds(
    lambda a, b, c, h: f"{a} {b} {c} {h}",
    st.integers(-5, 70000),
    st.integers(-5, 70000),
    st.integers(-5, 70000),
    st.sampled_from(["vps.example.org.", ".", "a..b.", "x", "vps.example.org", "\\032.org.", "1.2.3.4."]),
)
any_srv = srv_rdata() | other_rdata | srv_text

instance_names = st.one_of(
    st.text(max_size=80),
    st.builds(
        lambda sid, mid, apex: f"{sid}.{mid}.{apex}",
        st.sampled_from(["lab-a", "LAB-A", "a.b", "-a", "", "x" * 64, "é"]),
        st.sampled_from(
            [
                "_openflame._tcp",
                "_openflame._tcp.f.8",
                "_openflame._udp",
                "_openflame._tcp.fa.8",
                "_openflame._tcp.a",
                "_openflame._tcp.i",
                "_openflame._tcp.1.2.3.4.5.6.7.8.9.0.b.c.d",
            ]
        ),
        st.sampled_from([APEX, APEX + ".", APEX.upper(), "attacker.org", "x" + APEX, ""]),
    ),
)

SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(strings=any_txt)
@example(strings=[b"txtvers=2", b"url=http://[/", b"sha256=" + DIGEST.encode()])  # finding 4's first
@example(strings=[b"txtvers=2", b"url=" + URL.encode(), b"sha256=" + DIGEST.encode(), "ver=²".encode()])  # second
def test_txt_parser_raises_only_record_error(strings: list[bytes]) -> None:
    try:
        pairs = dnssd.parse_txt(strings)
    except dnssd.RecordError:
        event("refused")
        return
    event("accepted")
    assert pairs["txtvers"] in dnssd.ACCEPTED_TXT_VERSIONS
    # What the parser accepts builds an instance: nothing it lets through fails later.
    inst = dnssd.parse_instance("lab-a", GOOD_SRV, strings)
    assert (inst.manifest_url, inst.manifest_sha256) == (pairs["url"], pairs["sha256"])
    assert inst.manifest_version == (int(pairs["ver"]) if "ver" in pairs else None)


@SETTINGS
@given(rdata=any_srv)
def test_srv_parser_raises_only_record_error(rdata) -> None:
    try:
        host, port = dnssd.parse_srv(rdata)
    except dnssd.RecordError:
        event("refused")
        return
    event("accepted")
    assert dnssd.HOST_RE.match(host) and 1 <= port <= 65535


@SETTINGS
@given(name=instance_names)
def test_instance_name_parser_raises_only_record_error(name: str) -> None:
    try:
        sid, shard = dnssd.parse_instance_name(name, APEX)
    except dnssd.RecordError:
        event("refused")
        return
    event("accepted")
    want = dnssd.legacy_instance_name(sid, APEX) if shard is None else dnssd.instance_name(sid, APEX, shard)
    assert name.strip().rstrip(".").lower() == want


@SETTINGS
@given(srv=any_srv, strings=any_txt)
def test_parse_instance_raises_only_record_error(srv, strings: list[bytes]) -> None:
    try:
        inst = dnssd.parse_instance("lab-a", srv, strings)
    except dnssd.RecordError:
        return
    assert dnssd.HOST_RE.match(inst.host)


# ---------------------------------------------------------------- through discover(), real DNS


class World:
    """A real DNS server and a registry on loopback with two services: ``lab-a``, whose records
    stay good, and ``victim``, whose TXT, SRV and PTR each example replaces."""

    def __init__(self) -> None:
        self.docs: dict[str, bytes] = {}
        records = []
        self.registry = HttpServer({("GET", "/v1/manifests/"): self._manifest})
        for sid, domain, lon in (
            ("lab-a", "robotics.example.edu", -79.94380),
            ("victim", "museum.example.org", -79.94366),
        ):
            doc = sign_manifest(service_manifest(sid, domain, room_polygon(lon), expires_in=timedelta(days=1)), [REG])
            self.docs[sid] = doc
            url = f"{self.registry.url}/v1/manifests/{sid}"
            inst = dnssd.ServiceInstance(sid, f"vps.{domain}", 443, url, manifest_digest(doc), 1)
            cells = covering.cover_polygon(coverage.parse_coverage(room_polygon(lon))).cells
            records += dnssd.records_for_service(inst, cells, APEX)
        self.dns = DnsServer(APEX, records)
        self.victim_name = dnssd.instance_name("victim", APEX) + "."
        self.good = {k: list(v) for k, v in self.dns.zone.items()}
        self.victim_txt = next(rd for _, rd in self.dns.zone[(self.victim_name, "TXT")])
        self.victim_strings = [s for s in dns.rdata.from_text("IN", "TXT", self.victim_txt).strings]
        self.ptr_names = [k for k in self.dns.zone if k[1] == "PTR"]
        ks = KeySet()
        ks.add(REG.public_key)
        self.pin = RegistryPin(APEX, ks, url=self.registry.url)

    def _manifest(self, handler, body):
        sid = handler.path.rsplit("/", 1)[-1]
        return (200, "application/json", self.docs[sid]) if sid in self.docs else (404, "text/plain", b"no")

    def serve(self, srv: str | None, txt: list[bytes] | None, ptr: str | None) -> None:
        zone = {k: list(v) for k, v in self.good.items()}
        if srv is not None:
            zone[(self.victim_name, "SRV")] = [(300, srv)]
        if txt is not None:
            zone[(self.victim_name, "TXT")] = [(300, txt_text(txt))] if txt else []
        if ptr is not None:
            for k in self.ptr_names:
                zone[k] = [*zone[k], (60, ptr)]
        self.dns.zone = {k: v for k, v in zone.items() if v}
        self.dns.names = {k[0] for k in self.dns.zone}

    def discover(self):
        with tempfile.TemporaryDirectory() as state:
            cfg = ClientConfig((self.pin,), ResolverConfig(("127.0.0.1",), self.dns.port, 0.5), Path(state))

            async def go():
                async with Discoverer(cfg) as d:
                    return await d.discover(LAT, LON, 10.0)

            return asyncio.run(go())

    def close(self) -> None:
        self.dns.close()
        self.registry.close()


def txt_text(strings: list[bytes]) -> str:
    return dns.rdtypes.ANY.TXT.TXT(dns.rdataclass.IN, dns.rdatatype.TXT, strings).to_text()


@pytest.fixture(scope="module")
def world() -> Iterator[World]:
    w = World()
    yield w
    w.close()


ptr_targets = st.one_of(
    st.none(),
    st.sampled_from(
        [
            "evil._openflame._tcp.attacker.org.",
            f"a\\032b._openflame._tcp.{APEX}.",
            f"x._openflame._tcp.fa.8.{APEX}.",
            f"-a._openflame._tcp.{APEX}.",
            f"victim._openflame._tcp.{APEX}.",
            f"{APEX}.",
            ".",
        ]
    ),
    st.lists(label_bytes, min_size=1, max_size=4).map(lambda ls: dns.name.Name([*ls, b""]).to_text()),
)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
)
@given(
    srv=st.none() | srv_rdata().map(lambda r: r.to_text()), txt=st.none() | mutated_txt() | random_txt, ptr=ptr_targets
)
@example(srv=None, txt=None, ptr=None)  # untouched: the victim is found, so the property bites
@example(srv=None, txt=[b"txtvers=2", b"url=http://[/", b"sha256=" + DIGEST.encode()], ptr=None)
@example(srv=None, txt=["txtvers=2", f"url={URL}", f"sha256={DIGEST}", "ver=²"], ptr=None)
@example(srv="0 0 443 a\\032b.example.org.", txt=None, ptr="evil._openflame._tcp.attacker.org.")
def test_one_services_bad_records_drop_only_that_service(world: World, srv, txt, ptr) -> None:
    if txt is not None:
        txt = [s.encode() if isinstance(s, str) else s for s in txt]
        if txt == [] or txt == world.victim_strings:
            txt = None if txt else []
    world.serve(srv, txt, ptr)
    res = world.discover()  # the property: this returns, whatever the victim's records say
    found = {s.service_id for s in res.services}
    assert "lab-a" in found, (res.dropped, res.notes)
    dropped = {d.name: d for d in res.dropped}
    assert "lab-a" not in dropped
    if srv is None and txt is None:
        assert found == {"lab-a", "victim"}, res.dropped
    elif "victim" not in found:
        assert "victim" in dropped and dropped["victim"].reason and dropped["victim"].message, res.dropped
        event(f"victim dropped: {dropped['victim'].reason}")
    if ptr is not None:
        try:
            dnssd.parse_instance_name(ptr, APEX)
        except dnssd.RecordError:  # a PTR target that is no instance name: reported on its own
            assert any(d.reason == "bad_records" and d.name not in ("lab-a", "victim") for d in res.dropped)


def test_a_version_too_long_for_int_is_a_record_error() -> None:
    """No DNS answer carries it (a TXT string is at most 255 bytes), but a caller of the parser
    with its own strings gets a RecordError too, not int()'s ValueError."""
    with pytest.raises(dnssd.RecordError, match="too long"):
        dnssd.parse_instance("lab-a", GOOD_SRV, [*GOOD_TXT[:3], b"ver=" + b"9" * 5000])
