"""Admission control for ``POST /v1/localize`` (docs/node-guide.md "Admission"): at most
``inflight`` localizations decode and run at once, at most ``queued`` more wait (each at most
``wait_s``), and one client (its token, else its address) holds at most ``per_client`` of those
places; the rest are answered 503 with ``Retry-After`` at once, before their image is decoded,
and a client that comes back before its ``Retry-After`` has passed is refused again until it has.
When the node falls idle its allocator gives freed memory back to the system (``malloc_trim``).

Everything here runs on the event loop (no locks): a request takes a place with :meth:`enter`
before its work goes to the thread pool and gives it back with :meth:`leave` when that is done.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import hashlib
import logging
import math
import os
import time
from collections import deque
from dataclasses import dataclass

log = logging.getLogger(__name__)

#: Clients whose Retry-After is remembered at most (each a key and a time).
MAX_REMEMBERED = 4096


def default_inflight() -> int:
    """One localization per core this process may run on (each runs on one core: docs/node-guide.md "Hot path")."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


class Busy(Exception):
    """No place for this request now: answer 503 with ``Retry-After: retry_after_s``."""

    def __init__(self, kind: str, why: str, retry_after_s: int) -> None:
        super().__init__(why)
        self.kind, self.retry_after_s = kind, retry_after_s


@dataclass
class _Waiter:
    key: str
    future: asyncio.Future[None]


class Admission:
    def __init__(self, inflight: int, queued: int, per_client: int, wait_s: float, trim: bool = True) -> None:
        if inflight < 1 or queued < 0 or per_client < 1:
            raise ValueError("inflight and per_client at least 1, queued at least 0")
        self.inflight, self.queued, self.per_client, self.wait_s = inflight, queued, per_client, wait_s
        self.running = 0
        self.waiting: deque[_Waiter] = deque()
        self.by_client: dict[str, int] = {}
        self.refused = {"queue_full": 0, "client_share": 0, "wait": 0, "early": 0}
        # A refused client's Retry-After, by client: one that comes back before it is refused
        # again, place or no place, so places go to the clients that wait as they are told.
        self.not_before: dict[str, float] = {}
        self._trim = _malloc_trim() if trim else None
        self._service_s = 1.0  # a running mean of how long a place is held (for Retry-After)
        self._trimming = False

    @staticmethod
    def client_key(authorization: str | None, address: str | None) -> str:
        """A request's client: its bearer token (hashed: the key is logged and counted, the token
        must not be), else its address."""
        if authorization and authorization.lower().startswith("bearer "):
            return "token:" + hashlib.sha256(authorization[7:].strip().encode()).hexdigest()[:16]
        return f"address:{address or '?'}"

    def retry_after(self) -> int:
        """Seconds until a place is likely free: the queue ahead, served ``inflight`` at a time."""
        ahead = len(self.waiting) + max(0, self.running - self.inflight + 1)
        return max(1, math.ceil(self._service_s * (1 + ahead / self.inflight)))

    def check(self, key: str) -> None:
        """Raise :class:`Busy` now when :meth:`enter` would refuse at once (the client came back
        before the Retry-After it was given, its share or the queue is full): the server asks
        before it reads the request's body."""
        now = time.monotonic()
        until = self.not_before.get(key)
        if until is not None:
            if now < until:
                self.refused["early"] += 1
                raise Busy("early", "this client was asked to wait and came back early", math.ceil(until - now))
            del self.not_before[key]
        if self.by_client.get(key, 0) >= self.per_client:
            why = f"this client already has {self.per_client} localizations running or queued"
            self._refuse(key, "client_share", why)
        if (self.running >= self.inflight or self.waiting) and len(self.waiting) >= self.queued:
            self._refuse(key, "queue_full", f"{self.running} localizations running and {len(self.waiting)} queued")

    def _refuse(self, key: str, kind: str, why: str) -> None:
        self.refused[kind] += 1
        after = self.retry_after()
        if len(self.not_before) >= MAX_REMEMBERED:  # bounded: the expired first, then the oldest half
            now = time.monotonic()
            for k in [k for k, t in self.not_before.items() if t <= now]:
                del self.not_before[k]
            if len(self.not_before) >= MAX_REMEMBERED:
                for k in list(self.not_before)[: MAX_REMEMBERED // 2]:
                    del self.not_before[k]
        self.not_before[key] = time.monotonic() + after
        raise Busy(kind, why, after)

    async def enter(self, key: str) -> float:
        """Take a place (waiting in the queue when all are running); the seconds waited. Raises
        :class:`Busy` when the client's share or the queue is full, or the wait passes ``wait_s``."""
        self.check(key)
        if self.running < self.inflight and not self.waiting:
            self._take(key)
            return 0.0
        t0 = time.monotonic()
        w = _Waiter(key, asyncio.get_running_loop().create_future())
        self.waiting.append(w)
        self.by_client[key] = self.by_client.get(key, 0) + 1
        try:
            await asyncio.wait_for(asyncio.shield(w.future), self.wait_s)
        except (TimeoutError, asyncio.CancelledError) as e:
            if w.future.done() and not w.future.cancelled():
                # The place was handed over just as the wait ended: give it back.
                self.leave(key, 0.0)
            else:
                w.future.cancel()
                self._forget(w)
            if isinstance(e, asyncio.CancelledError):
                raise
            self._refuse(key, "wait", f"no localization place within {self.wait_s:g} s")
        return time.monotonic() - t0

    def leave(self, key: str, held_s: float) -> None:
        """Give a place back (``held_s``: how long it was held); the next in the queue takes it."""
        self._service_s = 0.8 * self._service_s + 0.2 * max(held_s, 0.01) if held_s else self._service_s
        self._drop(key)
        self.running -= 1
        while self.waiting:
            w = self.waiting.popleft()
            if w.future.done():  # a waiter that gave up (its slot in by_client is gone already)
                continue
            self.running += 1  # handed over: by_client already counts it
            w.future.set_result(None)
            return
        if self.running == 0 and self._trim is not None and not self._trimming:
            self._trimming = True
            asyncio.get_running_loop().run_in_executor(None, self._do_trim)

    def _take(self, key: str) -> None:
        self.running += 1
        self.by_client[key] = self.by_client.get(key, 0) + 1

    def _drop(self, key: str) -> None:
        n = self.by_client.get(key, 0) - 1
        if n > 0:
            self.by_client[key] = n
        else:
            self.by_client.pop(key, None)

    def _forget(self, w: _Waiter) -> None:
        try:
            self.waiting.remove(w)
        except ValueError:
            pass
        self._drop(w.key)

    def _do_trim(self) -> None:
        try:
            assert self._trim is not None
            self._trim(0)
        except Exception:  # the allocator's housekeeping must never fail a request
            log.exception("malloc_trim failed")
        finally:
            self._trimming = False

    def status(self) -> dict[str, object]:
        return {
            "inflight": self.inflight, "queued": self.queued, "per_client": self.per_client, "wait_s": self.wait_s,
            "running": self.running, "waiting": len(self.waiting), "refused": dict(self.refused),
        }  # fmt: skip


def _malloc_trim():  # type: ignore[no-untyped-def]
    """glibc's ``malloc_trim`` (every arena's free memory back to the system), or None elsewhere."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        f = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    f.argtypes, f.restype = [ctypes.c_size_t], ctypes.c_int
    return f
