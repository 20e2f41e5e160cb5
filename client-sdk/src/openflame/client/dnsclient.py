"""The DNS client of discovery: stub queries (UDP, TCP on truncation) to the configured or the
system name servers, and their cache. Answers are cached for their TTL; NXDOMAIN/NODATA for the
SOA's negative TTL (RFC 2308: min(SOA TTL, SOA MINIMUM)); SERVFAIL and timeouts are not cached."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import dns.asyncquery
import dns.exception
import dns.flags
import dns.message
import dns.name
import dns.rcode
import dns.rdatatype
import dns.resolver

from .config import ResolverConfig


class DnsUnavailable(Exception):
    """No configured name server answered."""


@dataclass(frozen=True)
class DnsAnswer:
    rcode: str  # NOERROR, NXDOMAIN
    records: tuple[Any, ...]  # dnspython rdata
    ttl: int
    from_cache: bool = False


class DnsCache:
    """TTL-respecting positive and negative cache keyed by (name, type)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, max_entries: int = 8192) -> None:
        self.clock = clock
        self.max_entries = max_entries
        self._d: dict[tuple[str, str], tuple[float, DnsAnswer]] = {}
        self.hits = 0
        self.misses = 0

    def get(self, name: str, rdtype: str) -> DnsAnswer | None:
        e = self._d.get((name, rdtype))
        if e is None or e[0] <= self.clock():
            self._d.pop((name, rdtype), None)
            self.misses += 1
            return None
        self.hits += 1
        a = e[1]
        return DnsAnswer(a.rcode, a.records, max(0, int(e[0] - self.clock())), True)

    def put(self, name: str, rdtype: str, answer: DnsAnswer) -> None:
        if answer.ttl <= 0:
            return
        if len(self._d) >= self.max_entries:  # drop the entry closest to expiry
            self._d.pop(min(self._d, key=lambda k: self._d[k][0]))
        self._d[(name, rdtype)] = (self.clock() + answer.ttl, answer)

    def clear(self) -> None:
        self._d.clear()


class DnsClient:
    """Stub queries (UDP, TCP on truncation) to the configured or system name servers."""

    def __init__(self, cfg: ResolverConfig, cache: DnsCache | None = None) -> None:
        ns = list(cfg.nameservers) or list(dns.resolver.Resolver().nameservers)
        if not ns:
            raise DnsUnavailable("no name servers configured and none in /etc/resolv.conf")
        self.nameservers = ns
        self.port = cfg.port
        self.timeout = cfg.timeout_s
        self.cache = cache or DnsCache()
        self.sent = 0  # queries that went to the network

    async def query(self, name: str, rdtype: str) -> DnsAnswer:
        name = name.rstrip(".").lower() + "."
        if (hit := self.cache.get(name, rdtype)) is not None:
            return hit
        q = dns.message.make_query(name, rdtype)
        q.flags |= dns.flags.RD
        last: Exception | None = None
        for server in self.nameservers:
            self.sent += 1
            try:
                r, _tcp = await dns.asyncquery.udp_with_fallback(q, server, timeout=self.timeout, port=self.port)
            except (dns.exception.DNSException, OSError) as e:
                last = e
                continue
            rc = r.rcode()
            if rc not in (dns.rcode.NOERROR, dns.rcode.NXDOMAIN):
                last = DnsUnavailable(f"{server} answered {dns.rcode.to_text(rc)} for {name} {rdtype}")
                continue
            want = dns.rdatatype.from_text(rdtype)
            qname = dns.name.from_text(name)
            rrs = [rr for rr in r.answer if rr.rdtype == want and rr.name == qname]
            if rrs:
                ans = DnsAnswer("NOERROR", tuple(x for rr in rrs for x in rr), min(rr.ttl for rr in rrs))
            else:
                soa = [rr for rr in r.authority if rr.rdtype == dns.rdatatype.SOA]
                # RFC 2308 §5: negative TTL = min(SOA TTL, SOA MINIMUM); no SOA, no caching.
                neg = min(soa[0].ttl, soa[0][0].minimum) if soa else 0
                ans = DnsAnswer(dns.rcode.to_text(rc), (), neg)
            self.cache.put(name, rdtype, ans)
            return ans
        raise DnsUnavailable(f"no name server answered {name} {rdtype}: {last}")
