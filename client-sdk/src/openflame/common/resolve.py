"""A development resolver override, as curl's ``--resolve host:port:address``.

A node's endpoint must lie under its organization's verified domain, so on one machine an app
cannot reach the node it has just discovered (``node.lab.example`` resolves nowhere, or
somewhere else). ``--resolve node.lab.example:8081:127.0.0.1`` sends that host and port to the
loopback address instead, keeping the URL, the ``Host`` header and the TLS server name (SNI and
certificate check) of the real name. It is off unless asked for, and only loopback addresses
are accepted: it is a way to test locally, never a way to send an app's traffic elsewhere.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable
from typing import Any

import httpx

#: (host, port) -> loopback address
Overrides = dict[tuple[str, int], str]


class ResolveError(ValueError):
    """A ``--resolve`` entry that is malformed or names a non-loopback address."""


def parse_resolve(entries: Iterable[str]) -> Overrides:
    """``host:port:address`` entries (an IPv6 address may be bracketed) as overrides."""
    out: Overrides = {}
    for entry in entries:
        host, sep, rest = entry.partition(":")
        port, sep2, address = rest.partition(":")
        if not (sep and sep2 and host and port.isdigit() and address):
            raise ResolveError(f"--resolve {entry!r}: expected host:port:address, e.g. node.lab.example:8081:127.0.0.1")
        address = address.strip("[]")
        try:
            ip = ipaddress.ip_address(address)
        except ValueError:
            raise ResolveError(f"--resolve {entry!r}: {address!r} is not an IP address") from None
        if not ip.is_loopback:
            raise ResolveError(
                f"--resolve {entry!r}: only loopback addresses (127.0.0.0/8, ::1) may be given; "
                "it is for testing on this machine"
            )
        if not 1 <= int(port) <= 65535:
            raise ResolveError(f"--resolve {entry!r}: port out of range")
        out[(host.lower().rstrip("."), int(port))] = str(ip)
    return out


def _default_port(url: httpx.URL) -> int:
    return url.port or (443 if url.scheme == "https" else 80)


def _rewrite(request: httpx.Request, overrides: Overrides) -> None:
    host = request.url.host.lower().rstrip(".")
    address = overrides.get((host, _default_port(request.url)))
    if address is not None:
        # The Host header was set from the real URL when the request was built; TLS checks the real name.
        request.url = request.url.copy_with(host=address)
        request.extensions = {**request.extensions, "sni_hostname": host}


class ResolvingTransport(httpx.BaseTransport):
    def __init__(self, overrides: Overrides, inner: httpx.BaseTransport | None = None) -> None:
        self.overrides, self.inner = overrides, inner or httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        _rewrite(request, self.overrides)
        return self.inner.handle_request(request)

    def close(self) -> None:
        self.inner.close()


class AsyncResolvingTransport(httpx.AsyncBaseTransport):
    def __init__(self, overrides: Overrides, inner: httpx.AsyncBaseTransport | None = None) -> None:
        self.overrides, self.inner = overrides, inner or httpx.AsyncHTTPTransport()

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        _rewrite(request, self.overrides)
        return await self.inner.handle_async_request(request)

    async def aclose(self) -> None:
        await self.inner.aclose()


#: Client options that belong to the transport: httpx ignores them on a client given a transport.
_TRANSPORT_OPTIONS = ("verify", "cert", "trust_env", "http1", "http2", "limits")


def _split(kw: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    transport = {k: kw[k] for k in _TRANSPORT_OPTIONS if k in kw}
    return transport, {k: v for k, v in kw.items() if k not in _TRANSPORT_OPTIONS}


def client(overrides: Overrides | None = None, **kw: Any) -> httpx.Client:
    """An httpx client that applies ``overrides`` (none: a plain client)."""
    if not overrides:
        return httpx.Client(**kw)
    transport_kw, kw = _split(kw)
    return httpx.Client(transport=ResolvingTransport(overrides, httpx.HTTPTransport(**transport_kw)), **kw)


def async_client(overrides: Overrides | None = None, **kw: Any) -> httpx.AsyncClient:
    """An httpx async client that applies ``overrides`` (none: a plain client)."""
    if not overrides:
        return httpx.AsyncClient(**kw)
    transport_kw, kw = _split(kw)
    inner = httpx.AsyncHTTPTransport(**transport_kw)
    return httpx.AsyncClient(transport=AsyncResolvingTransport(overrides, inner), **kw)


def is_overridden(url: str, overrides: Overrides | None) -> bool:
    """Whether requests to ``url`` go to a loopback address by an override (so the https_only
    policy treats its endpoint as loopback)."""
    if not overrides:
        return False
    u = httpx.URL(url)
    return (u.host.lower().rstrip("."), _default_port(u)) in overrides
