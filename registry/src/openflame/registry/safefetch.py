"""The registry's one way to fetch a URL it was handed by someone else (an organization's domain,
for http-01): bounded in every way an attacker could stretch it.

- The host is resolved first, and only public (globally routable) addresses are used: no
  loopback, private, link-local (cloud metadata at 169.254.169.254), shared, multicast or
  reserved ranges, unless the operator named the host in ``allow_private`` (a private network,
  the tests).
- The connection goes to the address that was checked (TLS still verifies the certificate
  against the host name): a second DNS answer cannot swap in a private address (rebinding).
- No redirects; the body is cut at ``max_bytes``; one deadline covers resolution, connection,
  TLS, headers and body, however slowly the server trickles.
- A failure is a :class:`FetchFailed` whose ``reason`` is a short generic word safe to show
  the caller (``unreachable``, ``refused``, ``too_large``, ...); the details go to the log only,
  so the registry cannot be used as a port scanner.
"""

from __future__ import annotations

import asyncio
import functools
import ipaddress
import logging
import socket
import ssl
import time
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit

import certifi
import dns.asyncresolver
import dns.exception
import dns.nameserver
import httpx

log = logging.getLogger("openflame.registry.fetch")


@functools.cache
def _tls_context() -> ssl.SSLContext:
    """One verifying TLS context for every fetch. Building one loads the CA bundle (about 30 to
    90 ms of CPU), and a fetch runs on the event loop: one new context per fetch let 40
    concurrent domain checks hold the loop for seconds before any of them sent a byte."""
    return ssl.create_default_context(cafile=certifi.where())


class FetchFailed(Exception):
    """The fetch did not give a usable answer; ``reason`` is generic, ``detail`` for the log."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(reason)
        self.reason, self.detail = reason, detail


@dataclass(frozen=True)
class Fetched:
    status: int
    body: bytes
    address: str


def is_public(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return bool(ip.is_global) and not ip.is_multicast


def resolver(servers: list[str], lifetime: float) -> dns.asyncresolver.Resolver:
    """A resolver on ``servers`` ('ip' or 'ip:port'; empty: the system's)."""
    if not servers:
        r = dns.asyncresolver.Resolver()
    else:
        r = dns.asyncresolver.Resolver(configure=False)
        ns = []
        for spec in servers:
            host, _, port = spec.rpartition(":") if spec.count(":") == 1 else (spec, "", "")
            ns.append(dns.nameserver.Do53Nameserver(host or spec, int(port) if port else 53))
        r.nameservers = ns
    r.lifetime = lifetime
    return r


async def _addresses(host: str, servers: list[str], deadline: float) -> list[str]:
    try:
        ipaddress.ip_address(host)
        return [host]
    except ValueError:
        pass
    r = resolver(servers, max(0.1, deadline - time.monotonic()))
    out: list[str] = []
    for rdtype in ("A", "AAAA"):
        try:
            ans = await r.resolve(host, rdtype)
        except dns.exception.DNSException:
            continue
        out += [a.address for a in ans]
    return out


async def fetch(
    url: str,
    *,
    max_bytes: int = 4096,
    timeout_s: float = 5.0,
    allow_private: bool = False,
    resolvers: list[str] | None = None,
) -> Fetched:
    """GET ``url`` under every bound in the module docstring."""
    try:
        return await asyncio.wait_for(_fetch(url, max_bytes, timeout_s, allow_private, resolvers or []), timeout_s)
    except TimeoutError:
        raise FetchFailed("timeout", f"GET {url}: no complete answer within {timeout_s} s") from None


async def _fetch(url: str, max_bytes: int, timeout_s: float, allow_private: bool, servers: list[str]) -> Fetched:
    deadline = time.monotonic() + timeout_s
    p = urlsplit(url)
    host = (p.hostname or "").lower()
    if p.scheme not in ("http", "https") or not host or p.username or p.password:
        raise FetchFailed("bad_url", f"{url}: not an absolute http(s) URL without credentials")
    addresses = await _addresses(host, servers, deadline)
    if not addresses:
        raise FetchFailed("unreachable", f"{host}: no A or AAAA record")
    usable = addresses if allow_private else [a for a in addresses if is_public(a)]
    if not usable:
        raise FetchFailed("refused", f"{host} resolves only to non-public addresses {addresses}")
    address = usable[0]
    netloc = f"[{address}]" if ":" in address else address
    if p.port:
        netloc += f":{p.port}"
    target = urlunsplit((p.scheme, netloc, p.path or "/", p.query, ""))
    headers = {"Host": host if not p.port else f"{host}:{p.port}", "User-Agent": "openflame-registry"}
    remaining = max(0.1, deadline - time.monotonic())
    timeout = httpx.Timeout(remaining)
    try:
        async with httpx.AsyncClient(
            follow_redirects=False, timeout=timeout, trust_env=False, verify=_tls_context()
        ) as client:
            req = client.build_request("GET", target, headers=headers, extensions={"sni_hostname": host})
            resp = await client.send(req, stream=True)
            try:
                body = bytearray()
                async for chunk in resp.aiter_bytes():
                    body += chunk
                    if len(body) > max_bytes:
                        raise FetchFailed("too_large", f"GET {url}: body over {max_bytes} bytes")
                return Fetched(resp.status_code, bytes(body), address)
            finally:
                await resp.aclose()
    except httpx.HTTPError as e:
        raise FetchFailed("unreachable", f"GET {url} via {address}: {type(e).__name__}: {e}") from None
    except (OSError, socket.gaierror) as e:
        raise FetchFailed("unreachable", f"GET {url} via {address}: {e}") from None
