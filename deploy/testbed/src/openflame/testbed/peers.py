"""Small real network peers on 127.0.0.1: authoritative UDP DNS servers and an HTTP server.

Not mocks: the code under test talks to them over sockets with its real DNS and HTTP code.
Used by the tests (discovery, domain proofs, fan-out) and the registry benchmark.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Callable
from email.parser import BytesParser
from email.policy import default as email_policy
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import dns.flags
import dns.message
import dns.rcode
import dns.rdatatype
import dns.rrset


class _UdpDns:
    """The socket loop: every query goes to :meth:`answer`, which fills the response."""

    def __init__(self) -> None:
        self.queries = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self._stop = False
        self._t = threading.Thread(target=self._serve, daemon=True)
        self._t.start()

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def answer(self, q: dns.message.Message, r: dns.message.Message) -> None:
        raise NotImplementedError

    def _serve(self) -> None:
        self.sock.settimeout(0.2)
        while not self._stop:
            try:
                data, peer = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.queries += 1
            try:
                q = dns.message.from_wire(data)
            except Exception:  # not DNS: drop it, as a server would
                continue
            r = dns.message.make_response(q)
            r.flags |= dns.flags.AA
            self.answer(q, r)
            self.sock.sendto(r.to_wire(), peer)

    def close(self) -> None:
        self._stop = True
        self._t.join(2)
        self.sock.close()


class DnsServer(_UdpDns):
    """Authoritative answers from ``records`` (owner, ttl, type, rdata text); NXDOMAIN/NODATA
    carry the apex SOA (MINIMUM = ``negative_ttl``)."""

    def __init__(self, apex: str, records: list[tuple[str, int, str, str]], negative_ttl: int = 60) -> None:
        self.apex = apex.rstrip(".") + "."
        self.zone: dict[tuple[str, str], list[tuple[int, str]]] = {}
        for owner, ttl, rtype, rdata in records:
            self.zone.setdefault((owner.rstrip(".").lower() + ".", rtype), []).append((ttl, rdata))
        self.names = {k[0] for k in self.zone}
        self.soa = f"ns.{self.apex} admin.{self.apex} 1 3600 600 86400 {negative_ttl}"
        super().__init__()

    def answer(self, q: dns.message.Message, r: dns.message.Message) -> None:
        qn = q.question[0]
        name, rtype = qn.name.to_text().lower(), dns.rdatatype.to_text(qn.rdtype)
        rows = self.zone.get((name, rtype))
        if rows:
            r.answer.append(dns.rrset.from_text_list(name, min(t for t, _ in rows), "IN", rtype, [d for _, d in rows]))
            return
        if name not in self.names:
            r.set_rcode(dns.rcode.NXDOMAIN)
        r.authority.append(dns.rrset.from_text(self.apex, 300, "IN", "SOA", self.soa))


class TxtDnsServer(_UdpDns):
    """A domain's own DNS, from dicts that tests change as they go: TXT records (``records``,
    name -> values: where an organization publishes its dns-01 challenge) and addresses
    (``addresses``, name -> A/AAAA values: where its web server is, or claims to be)."""

    def __init__(self) -> None:
        self.records: dict[str, list[str]] = {}
        self.addresses: dict[str, list[str]] = {}
        super().__init__()

    def answer(self, q: dns.message.Message, r: dns.message.Message) -> None:
        question = q.question[0]
        name = question.name.to_text().rstrip(".").lower()
        values, addrs = self.records.get(name), self.addresses.get(name)
        if values is None and addrs is None:
            r.set_rcode(dns.rcode.NXDOMAIN)
        elif question.rdtype == dns.rdatatype.TXT and values:
            r.answer.append(dns.rrset.from_text(question.name, 60, "IN", "TXT", *[f'"{v}"' for v in values]))
        elif question.rdtype in (dns.rdatatype.A, dns.rdatatype.AAAA) and addrs:
            v6 = question.rdtype == dns.rdatatype.AAAA
            want = [a for a in addrs if (":" in a) == v6]
            if want:
                r.answer.append(dns.rrset.from_text(question.name, 60, "IN", "AAAA" if v6 else "A", *want))


Route = Callable[[BaseHTTPRequestHandler, bytes], tuple[int, str, bytes] | None]


class HttpServer:
    """``routes``: {(method, path prefix): fn(handler, body) -> (status, content type, body)};
    a route that returns None has answered by itself (or means to hang up)."""

    def __init__(self, routes: dict[tuple[str, str], Route]) -> None:
        self.routes = routes
        self.hits: list[str] = []
        outer = self

        class H(BaseHTTPRequestHandler):
            def log_message(self, *a: object) -> None:
                pass

            def _go(self, method: str) -> None:
                n = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(n) if n else b""
                path = self.path.split("?", 1)[0]
                outer.hits.append(f"{method} {self.path}")
                for (m, p), fn in outer.routes.items():
                    if m == method and path.startswith(p):
                        out = fn(self, body)
                        if out is None:
                            return
                        status, ctype, data = out
                        try:
                            self.send_response(status)
                            self.send_header("Content-Type", ctype)
                            self.send_header("Content-Length", str(len(data)))
                            self.end_headers()
                            self.wfile.write(data)
                        except (BrokenPipeError, ConnectionResetError):
                            pass
                        return
                self.send_error(404)

            def do_GET(self) -> None:
                self._go("GET")

            def do_POST(self) -> None:
                self._go("POST")

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self._t = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._t.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class WellKnownServer(HttpServer):
    """An organization's web server for http-01: answers /.well-known/openflame-challenge/<token>
    with the token, for the tokens in ``tokens``."""

    PREFIX = "/.well-known/openflame-challenge/"

    def __init__(self) -> None:
        self.tokens: set[str] = set()

        def challenge(handler: BaseHTTPRequestHandler, _body: bytes) -> tuple[int, str, bytes]:
            tok = handler.path[len(self.PREFIX) :]
            return (200, "text/plain", tok.encode()) if tok in self.tokens else (404, "text/plain", b"no such token")

        super().__init__({("GET", self.PREFIX): challenge})


def form_parts(handler: BaseHTTPRequestHandler, body: bytes) -> dict[str, bytes]:
    """A multipart/form-data body (a localization request's ``request`` and ``image``) by part name."""
    msg = BytesParser(policy=email_policy).parsebytes(
        f"Content-Type: {handler.headers['Content-Type']}\r\n\r\n".encode() + body
    )
    return {p.get_param("name", header="content-disposition"): p.get_payload(decode=True) for p in msg.iter_parts()}
