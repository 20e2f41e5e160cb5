"""Rate limits: token buckets per client address (every request) and per organization (every
authenticated request of an organization's token). Over the limit, the answer is HTTP 429 with
``Retry-After`` (whole seconds) and the usual error body.

The client address is the connection's peer, or, when the peer is one of ``trusted_proxies``,
the last address of its ``X-Forwarded-For``. The tables hold at most ``MAX_KEYS`` keys each
(the least recently seen are dropped), so many source addresses cannot exhaust memory. Limits
are per registry process: an operator running several behind a load balancer divides them.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

from starlette.types import ASGIApp, Receive, Scope, Send

from openflame.protocol.api import ErrorOut

MAX_KEYS = 100_000


class RateLimited(Exception):
    def __init__(self, retry_after_s: float, what: str) -> None:
        super().__init__(what)
        self.retry_after_s, self.what = retry_after_s, what


class Buckets:
    """Token buckets: ``rate`` tokens a second up to ``burst``; thread-safe."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self._b: OrderedDict[str, tuple[float, float]] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """Take one token; 0 when allowed, else the seconds until one is available."""
        if self.rate <= 0:
            return 0.0
        now = self.clock()
        with self._lock:
            tokens, last = self._b.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            wait = 0.0
            if tokens >= 1.0:
                tokens -= 1.0
            else:
                wait = (1.0 - tokens) / self.rate
            self._b[key] = (tokens, now)
            while len(self._b) > MAX_KEYS:
                self._b.popitem(last=False)
            return wait


def client_address(scope: Scope, trusted_proxies: frozenset[str]) -> str:
    peer = (scope.get("client") or ("unknown", 0))[0]
    if peer in trusted_proxies:
        for k, v in scope.get("headers", []):
            if k == b"x-forwarded-for":
                hops = [h.strip() for h in v.decode("latin-1").split(",") if h.strip()]
                if hops:
                    return hops[-1]
    return peer


async def send_429(send: Send, retry_after_s: float, what: str) -> None:
    body = ErrorOut(error="rate_limited", message=f"too many requests from {what}; retry later").model_dump_json(
        exclude_none=True
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 429,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"retry-after", str(max(1, math.ceil(retry_after_s))).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class PerAddressLimit:
    """ASGI middleware: one bucket per client address, before any work is done."""

    def __init__(self, app: ASGIApp, buckets: Buckets, trusted_proxies: frozenset[str]) -> None:
        self.app, self.buckets, self.trusted = app, buckets, trusted_proxies

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") == "/health":
            await self.app(scope, receive, send)
            return
        addr = client_address(scope, self.trusted)
        wait = self.buckets.take(addr)
        if wait > 0:
            await send_429(send, wait, "this address")
            return
        await self.app(scope, receive, send)
