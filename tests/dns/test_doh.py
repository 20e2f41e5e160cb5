"""The DoH front (gobuild/plugin/dohfront) in the real slim CoreDNS: RFC 8484 GET and POST over TLS
with the set-up's self-signed certificate, the CORS headers a browser needs, the preflight, the
refusals (origin, size, content type, method) and HTTP cache lifetimes from the DNS TTLs."""

from __future__ import annotations

import base64
import ssl
from collections.abc import Iterator
from pathlib import Path

import dns.message
import dns.rcode
import dns.rdatatype
import httpx
import pytest

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsError, CoreDnsServer, CorefileOptions, DohOptions, render_corefile
from openflame.dns.tlscert import ensure_local_cert, spki_sha256_b64
from openflame.dns.zones import ZonePublisher
from openflame.protocol import dnssd
from openflame.protocol.publication import PublishedSet
from tests.dns.conftest import APEX, make_settings
from tests.dns.helpers import service

ALLOWED = "https://app.example"


@pytest.fixture(scope="module")
def doh(coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path, object]]:
    base = tmp_path_factory.mktemp("doh")
    cert, key = ensure_local_cert(base / "tls")
    publisher = ZonePublisher(base / "zones", make_settings())
    svc = service("lab-a")
    publisher.publish(PublishedSet(APEX, 1, (svc,)))
    port, doh_port = free_port(), free_port()
    opts = CorefileOptions(
        base / "zones", publisher.origins(), port, reload="200ms",
        doh=DohOptions(f"127.0.0.1:{doh_port}", cert, key, (ALLOWED, "http://127.0.0.1:9")),
    )  # fmt: skip
    server = CoreDnsServer(opts, binary=coredns_binary, workdir=base / "run").start()
    try:
        yield f"https://127.0.0.1:{doh_port}/dns-query", cert, svc
    finally:
        server.stop()


def wire(name: str, rdtype: str) -> bytes:
    q = dns.message.make_query(name, rdtype)
    q.id = 0  # RFC 8484 §4.1
    return q.to_wire()


def client(cert: Path) -> httpx.Client:
    return httpx.Client(verify=ssl.create_default_context(cafile=str(cert)), timeout=5)


def test_get_and_post_answer_with_cors_for_an_allowed_origin(doh):
    url, cert, svc = doh
    name = dnssd.browse_name(svc.cells[0], APEX) + "."
    with client(cert) as c:
        q = base64.urlsafe_b64encode(wire(name, "PTR")).rstrip(b"=").decode()
        r = c.get(url, params={"dns": q}, headers={"Origin": ALLOWED, "Accept": "application/dns-message"})
        assert r.status_code == 200 and r.headers["content-type"] == "application/dns-message"
        assert r.headers["access-control-allow-origin"] == ALLOWED
        assert "Origin" in r.headers["vary"]
        m = dns.message.from_wire(r.content)
        assert m.rcode() == dns.rcode.NOERROR
        names = sorted(rr.target.to_text() for rrset in m.answer for rr in rrset)
        # the version-2 name, and the version-1 one this version still publishes (legacy_names)
        want = [dnssd.instance_name("lab-a", APEX) + ".", dnssd.legacy_instance_name("lab-a", APEX) + "."]
        assert names == sorted(want)
        assert r.headers["cache-control"] == f"max-age={dnssd.CELL_TTL}"
        h = {"Origin": ALLOWED, "Content-Type": "application/dns-message"}
        p = c.post(url, content=wire(name, "PTR"), headers=h)
        assert p.status_code == 200 and p.headers["access-control-allow-origin"] == ALLOWED
        assert dns.message.from_wire(p.content).answer == m.answer
        # no Origin: not a cross-origin browser request; answered, no CORS headers
        n = c.get(url, params={"dns": q})
        assert n.status_code == 200 and "access-control-allow-origin" not in n.headers


def test_preflight_and_refusals(doh):
    url, cert, _ = doh
    with client(cert) as c:
        pre = c.options(url, headers={"Origin": ALLOWED, "Access-Control-Request-Method": "POST",
                                      "Access-Control-Request-Headers": "content-type"})  # fmt: skip
        assert pre.status_code == 204
        assert pre.headers["access-control-allow-origin"] == ALLOWED
        assert "POST" in pre.headers["access-control-allow-methods"]
        assert "content-type" in pre.headers["access-control-allow-headers"].lower()
        q = base64.urlsafe_b64encode(wire(APEX + ".", "SOA")).rstrip(b"=").decode()
        other = c.get(url, params={"dns": q}, headers={"Origin": "https://evil.example"})
        assert other.status_code == 403 and "access-control-allow-origin" not in other.headers
        assert c.options(url, headers={"Origin": "https://evil.example"}).status_code == 403
        big = c.post(url, content=b"\0" * 70000, headers={"Content-Type": "application/dns-message"})
        assert big.status_code == 413
        assert c.post(url, content=wire(APEX + ".", "SOA"), headers={"Content-Type": "text/plain"}).status_code == 415
        assert c.get(url, params={"dns": "!!!"}).status_code == 400
        assert c.get(url, params={"dns": base64.urlsafe_b64encode(b"\1\2\3").decode()}).status_code == 400
        assert c.put(url, content=b"").status_code == 405
        assert c.get(url.replace("/dns-query", "/other")).status_code == 404


def test_negative_answer_carries_the_soa_lifetime(doh):
    url, cert, _ = doh
    with client(cert) as c:
        q = base64.urlsafe_b64encode(wire(f"_openflame._tcp.z.z.z.{APEX}.", "PTR")).rstrip(b"=").decode()
        r = c.get(url, params={"dns": q})
        m = dns.message.from_wire(r.content)
        assert m.rcode() == dns.rcode.NXDOMAIN
        soa = next(rrset for rrset in m.authority if rrset.rdtype == dns.rdatatype.SOA)
        assert r.headers["cache-control"] == f"max-age={min(soa.ttl, soa[0].minimum)}"


def test_corefile_and_options():
    doh = DohOptions("0.0.0.0:8443", Path("/c.pem"), Path("/k.pem"))
    opts = CorefileOptions(Path("/z"), [APEX, f"d.{APEX}"], 5353, doh=doh)
    text = render_corefile(opts)
    apex_block = text.split(f"{APEX}:5353 {{")[1].split("\n}")[0]
    assert "dohfront {" in apex_block and "upstream 127.0.0.1:5353" in apex_block and "origins *" in apex_block
    assert text.count("dohfront") == 1  # one front for every zone
    with pytest.raises(CoreDnsError):
        DohOptions("127.0.0.1:8443", Path("/c.pem"), None)
    with pytest.raises(CoreDnsError):
        DohOptions("8443")
    with pytest.raises(CoreDnsError):
        DohOptions("127.0.0.1:8443", origins=("app.example",))


def test_local_cert_is_made_once_and_pinnable(tmp_path):
    c1, k1 = ensure_local_cert(tmp_path)
    c2, _ = ensure_local_cert(tmp_path)
    assert c1 == c2 and c1.read_bytes() == c2.read_bytes()
    assert (k1.stat().st_mode & 0o777) == 0o600
    assert len(base64.b64decode(spki_sha256_b64(c1))) == 32
