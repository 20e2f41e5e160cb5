"""Discovery: DNS-SD over the protocol's query cells, manifest fetch and verification.

For each pinned registry (docs/protocol.md §5, §6, §9, §12):

1. ``covering.query_cells`` gives the cells of the error circle and their ancestors; their
   ``dnssd.browse_name`` PTR names are queried in parallel (a concurrency cap bounds the burst);
2. each PTR target's SRV and TXT are queried (``dnssd.parse_instance``): a version-2 instance
   name under its shard, or a version-1 name directly under the apex (read for one more
   version; the version-2 name wins when a service has both);
3. each manifest is fetched with httpx and verified by ``signing.ManifestVerifier`` against the
   pinned keys, the TXT digest and a persistent version store (rollback survives restarts);
4. the manifest's coverage is checked against the circle (``covering.coverage_meets_circle``);
5. with what the device knows of its height (``vertical``: the fix's altitude and vertical
   accuracy, or a level the app names), the vertical rule (``protocol.levels``, docs/protocol.md
   §8.2): a service whose TXT level hint already excludes the device's floor is left out before
   its manifest is fetched (§6.1), one whose signed levels exclude it after; the rest are ranked
   same floor first;
6. the app's policy is applied.

Answers are cached for their TTL; NXDOMAIN/NODATA are cached for the SOA's negative TTL
(RFC 2308: min(SOA TTL, SOA MINIMUM)); SERVFAIL and timeouts are not cached. When DNS is
unreachable or the circle is beyond the DNS bound (``QueryTooLarge``), the registry's HTTP
discovery ``GET <discovery_url>?lat=&lon=&radius=`` is used; if that fails too, the radius is
clamped to the guaranteed bound and the result is marked ``partial``. Every service that is
left out is reported with a stable reason the app can read.

The DNS client and its cache are :mod:`openflame.client.dnsclient` (importable from here too).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

import httpx
from pydantic import ValidationError

from openflame.common.resolve import async_client, is_overridden
from openflame.protocol import covering, dnssd, levels
from openflame.protocol.api import DiscoveredService as DiscoveryRow
from openflame.protocol.api import DiscoveryAnswer
from openflame.protocol.manifest import MAX_MANIFEST_BYTES, ServiceManifest
from openflame.protocol.signing import ManifestRejected, ManifestVerifier, VersionStore
from openflame.protocol.timefmt import parse_time

from .config import ClientConfig, FileVersionStore, RegistryPin
from .dnsclient import DnsAnswer, DnsCache, DnsClient, DnsUnavailable
from .policy import Policy

__all__ = [
    "MAX_DISCOVERY_BYTES",
    "MAX_MANIFEST_BYTES",
    "DiscoveredService",
    "Discoverer",
    "DiscoveryResult",
    "DnsAnswer",
    "DnsCache",
    "DnsClient",
    "DnsUnavailable",
    "Dropped",
]

#: The largest HTTP discovery answer read (the registry lists at most 1000 services of ~300 bytes).
MAX_DISCOVERY_BYTES = 1 << 20


def _prefer(name: str, current: str, sid: str, apex: str) -> bool:
    """Between two instance names of one service: the version-2 name over the version-1 one, and
    among version-2 names the one of the default shard, else the smaller (deterministic)."""
    legacy = dnssd.legacy_instance_name(sid, apex)
    if (name == legacy) != (current == legacy):
        return current == legacy
    default = dnssd.instance_name(sid, apex)
    if (name == default) != (current == default):
        return name == default
    return name < current


@dataclass(frozen=True)
class DiscoveredService:
    service_id: str
    registry: str
    instance: dnssd.ServiceInstance
    manifest: ServiceManifest
    digest: str
    via: str  # dns | http
    level: levels.LevelVerdict | None = None  # the vertical rule's verdict: meets or unknown

    def to_json(self) -> dict[str, Any]:
        m = self.manifest
        return {
            "service_id": self.service_id,
            "registry": self.registry,
            "organization": m.organization.domain,
            "endpoint": m.endpoint.url,
            "host": self.instance.host,
            "port": self.instance.port,
            "version": m.version,
            "sha256": self.digest,
            "frame_id": m.map.frame_id,
            "metric_scale": m.map.metric_scale,
            "geo_registered": m.map.geo_anchor is not None,
            "expires": m.expires,
            "via": self.via,
            "building": m.coverage.building.id if m.coverage.building else None,
            "levels": [lv.ordinal for lv in m.coverage.levels or []],
            "level_verdict": self.level.verdict if self.level else None,
        }


@dataclass(frozen=True)
class Dropped:
    name: str  # service id, or the record name when no id is known
    registry: str
    # a verifier reason code, or bad_records, out_of_range, other_level, endpoint_mismatch, fetch_failed, policy: ...
    reason: str
    message: str

    def to_json(self) -> dict[str, str]:
        return {"name": self.name, "registry": self.registry, "reason": self.reason, "message": self.message}


@dataclass
class DiscoveryResult:
    services: list[DiscoveredService] = field(default_factory=list)
    dropped: list[Dropped] = field(default_factory=list)
    partial: bool = False
    methods: dict[str, str] = field(default_factory=dict)  # apex -> dns | http | dns-clamped | failed
    names_queried: int = 0
    dns_sent: int = 0
    manifests_fetched: int = 0  # documents fetched over HTTP (not the ones reused by digest)
    elapsed_ms: float = 0.0
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "services": [s.to_json() for s in self.services],
            "dropped": [d.to_json() for d in self.dropped],
            "partial": self.partial,
            "methods": self.methods,
            "names_queried": self.names_queried,
            "dns_queries_sent": self.dns_sent,
            "manifests_fetched": self.manifests_fetched,
            "elapsed_ms": round(self.elapsed_ms, 3),
            "notes": self.notes,
        }


class Discoverer:
    """Finds and verifies the services around a fix, for every pinned registry."""

    def __init__(
        self,
        config: ClientConfig,
        *,
        http: httpx.AsyncClient | None = None,
        dns_client: DnsClient | None = None,
        version_stores: dict[str, VersionStore] | None = None,
        concurrency: int = 32,
        http_timeout_s: float = 5.0,
    ) -> None:
        self.config = config
        self.dns = dns_client or DnsClient(config.resolver)
        self._http = http
        self._own_http = http is None
        self.http_timeout_s = http_timeout_s
        self._sem = asyncio.Semaphore(concurrency)
        self._stores = version_stores or {}
        self._verifiers: dict[str, ManifestVerifier] = {}
        self._manifests: dict[tuple[str, str], tuple[str, ServiceManifest]] = {}  # (apex, sid) -> digest

    async def __aenter__(self) -> Discoverer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        if self._own_http and self._http is not None:
            await self._http.aclose()
            self._http = None

    @property
    def http(self) -> httpx.AsyncClient:
        if self._http is None:
            self._http = async_client(self.config.resolve, timeout=self.http_timeout_s, follow_redirects=False)
        return self._http

    def verifier(self, pin: RegistryPin) -> ManifestVerifier:
        if pin.apex not in self._verifiers:
            store = self._stores.get(pin.apex) or FileVersionStore(self.config.state_dir / f"versions-{pin.apex}.json")
            self._verifiers[pin.apex] = ManifestVerifier(pin.keys, registry=pin.apex, versions=store)
        return self._verifiers[pin.apex]

    async def discover(
        self,
        lat: float,
        lon: float,
        radius_m: float,
        policy: Policy | None = None,
        vertical: levels.Vertical | None = None,
    ) -> DiscoveryResult:
        """The services around (lat, lon, radius_m); with ``vertical``, only those on a floor the
        device can be on, same floor first."""
        t0 = time.perf_counter()
        sent0 = self.dns.sent
        res = DiscoveryResult()
        for pin in self.config.registries:
            await self._discover_one(pin, lat, lon, radius_m, res, vertical)
        policy = policy or Policy()  # the defaults apply too (https_only)
        keep = []
        for s in res.services:
            why = policy.check(
                s.service_id, s.manifest.organization.domain, s.manifest.endpoint.host,
                urlsplit(s.manifest.endpoint.url).scheme, is_overridden(s.manifest.endpoint.url, self.config.resolve),
            )  # fmt: skip
            if why:
                res.dropped.append(Dropped(s.service_id, s.registry, why, why))
            else:
                keep.append(s)
        keep.sort(key=lambda s: s.level.rank if s.level else 1)  # same floor first; stable otherwise
        res.services = keep
        res.dns_sent = self.dns.sent - sent0
        res.elapsed_ms = (time.perf_counter() - t0) * 1e3
        return res

    # ------------------------------------------------------------------ one registry

    async def _discover_one(
        self, pin: RegistryPin, lat: float, lon: float, r: float, res: DiscoveryResult, vt: levels.Vertical | None
    ) -> None:
        try:
            plan = covering.query_cells(lat, lon, r, pin.precision, pin.max_query_cells)
        except covering.QueryTooLarge as e:
            res.notes.append(f"{pin.apex}: {e}")
            if await self._http_discovery(pin, lat, lon, r, res, vt):
                return
            plan = self._clamped_plan(pin, lat, lon, r)
            res.partial = True
            res.methods[pin.apex] = "dns-clamped"
            res.notes.append(f"{pin.apex}: HTTP discovery unavailable; DNS radius clamped, results are partial")
        try:
            await self._dns_discovery(pin, plan, lat, lon, r, res, vt)
            res.methods.setdefault(pin.apex, "dns")
        except DnsUnavailable as e:
            res.notes.append(f"{pin.apex}: DNS unavailable ({e})")
            if not await self._http_discovery(pin, lat, lon, r, res, vt):
                res.partial = True
                res.methods[pin.apex] = "failed"

    def _clamped_plan(self, pin: RegistryPin, lat: float, lon: float, r: float) -> covering.QueryPlan:
        lo, hi = 0.0, min(r, covering.MAX_QUERY_RADIUS_M)
        best = covering.query_cells(lat, lon, 0.0, pin.precision, pin.max_query_cells)
        for _ in range(20):  # bisection on the largest radius within the cap
            mid = (lo + hi) / 2
            try:
                best, lo = covering.query_cells(lat, lon, mid, pin.precision, pin.max_query_cells), mid
            except covering.QueryTooLarge:
                hi = mid
        return best

    async def _q(self, name: str, rdtype: str) -> DnsAnswer:
        async with self._sem:
            return await self.dns.query(name, rdtype)

    async def _dns_discovery(
        self,
        pin: RegistryPin,
        plan: covering.QueryPlan,
        lat: float,
        lon: float,
        r: float,
        res: DiscoveryResult,
        vt: levels.Vertical | None = None,
    ) -> None:
        names = [dnssd.browse_name(c, pin.apex) for c in plan.all_cells]
        res.names_queried += len(names)
        answers = await asyncio.gather(*(self._q(n, "PTR") for n in names), return_exceptions=True)
        failed = [a for a in answers if isinstance(a, BaseException)]
        if failed and len(failed) == len(answers):
            raise DnsUnavailable(str(failed[0]))
        if failed:
            res.partial = True
            res.notes.append(f"{pin.apex}: {len(failed)} of {len(names)} PTR queries failed; results are partial")
        # PTR targets of either version (docs/protocol.md §6): one instance name per service id,
        # the version-2 (sharded) name when both are published.
        targets: dict[str, str] = {}
        for a in answers:
            if isinstance(a, BaseException):
                continue
            for rd in a.records:
                target = rd.target.to_text()
                try:
                    sid, _shard = dnssd.parse_instance_name(target, pin.apex)
                except dnssd.RecordError as e:
                    res.dropped.append(Dropped(target, pin.apex, "bad_records", str(e)))
                    continue
                name = target.rstrip(".").lower()
                if sid not in targets or _prefer(name, targets[sid], sid, pin.apex):
                    targets[sid] = name
        found = await asyncio.gather(*(self._instance(pin, sid, name, res) for sid, name in targets.items()))
        entries = []
        for sid, inst in zip(targets, found, strict=True):
            if inst is None:
                continue
            if levels.hint_excludes(inst.level_hint, vt):
                # The TXT hint is a superset of the signed levels: the manifest would exclude it too.
                why = f"the DNS level hint ({' '.join(inst.level_hint.txt_strings())}) excludes the device's floor"  # type: ignore[union-attr]
                res.dropped.append(Dropped(sid, pin.apex, "other_level", why))
                continue
            entries.append((sid, inst))
        await self._verify_all(pin, entries, lat, lon, r, "dns", res, vt)

    async def _instance(
        self, pin: RegistryPin, sid: str, name: str, res: DiscoveryResult
    ) -> dnssd.ServiceInstance | None:
        res.names_queried += 2
        try:
            srv, txt = await asyncio.gather(self._q(name, "SRV"), self._q(name, "TXT"))
        except DnsUnavailable as e:
            res.dropped.append(Dropped(sid, pin.apex, "dns_failed", str(e)))
            res.partial = True
            return None
        if not srv.records or not txt.records:
            res.dropped.append(
                Dropped(sid, pin.apex, "bad_records", f"{name} has no {'SRV' if not srv.records else 'TXT'}")
            )
            return None
        try:
            return dnssd.parse_instance(sid, srv.records[0], list(txt.records[0].strings))
        except dnssd.RecordError as e:
            res.dropped.append(Dropped(sid, pin.apex, "bad_records", str(e)))
            return None

    async def _http_discovery(
        self, pin: RegistryPin, lat: float, lon: float, r: float, res: DiscoveryResult, vt: levels.Vertical | None
    ) -> bool:
        if not pin.discovery_url:
            return False
        try:
            raw = await self._fetch(pin.discovery_url, params={"lat": lat, "lon": lon, "radius": r},
                                    limit=MAX_DISCOVERY_BYTES)  # fmt: skip
            if len(raw) > MAX_DISCOVERY_BYTES:
                raise ValueError(f"the answer is over {MAX_DISCOVERY_BYTES} bytes")
            body = DiscoveryAnswer.model_validate_json(raw)
        except (httpx.HTTPError, ValidationError, ValueError) as e:
            res.notes.append(f"{pin.apex}: HTTP discovery failed: {str(e).splitlines()[0]}")
            return False
        if body.truncated:
            n = len(body.services)
            res.notes.append(f"{pin.apex}: HTTP discovery listed only the first {n} services (truncated)")
        entries = []
        for raw in body.services:  # each row on its own: one bad row drops that service, not the answer
            try:
                row = DiscoveryRow.model_validate(raw)
                if not row.manifest_sha256:
                    raise dnssd.RecordError("HTTP discovery row has no manifest_sha256")
                sid = dnssd.validate_service_id(row.service_id)
                inst = dnssd.ServiceInstance(sid, row.host, row.port, row.manifest_url, row.manifest_sha256,
                                             row.manifest_version)  # fmt: skip
            except (ValidationError, ValueError) as e:
                name = str(raw.get("service_id", "?")) if isinstance(raw, dict) else "?"
                res.dropped.append(Dropped(name, pin.apex, "bad_records", str(e).splitlines()[0]))
                continue
            entries.append((sid, inst))
        res.methods[pin.apex] = "http"
        await self._verify_all(pin, entries, lat, lon, r, "http", res, vt)
        return True

    # ------------------------------------------------------------------ manifests

    async def _verify_all(self, pin, entries, lat, lon, r, via, res, vt=None) -> None:
        out = await asyncio.gather(*(self._verify(pin, sid, inst, lat, lon, r, via, vt, res) for sid, inst in entries))
        for item in out:
            (res.services if isinstance(item, DiscoveredService) else res.dropped).append(item)

    async def _fetch(self, url: str, params: dict | None = None, limit: int = MAX_MANIFEST_BYTES) -> bytes:
        """GET with the body cut one byte past ``limit`` (the caller sees it is over): no answer
        is read unbounded."""
        async with self._sem, self.http.stream("GET", url, params=params) as resp:
            resp.raise_for_status()
            buf = bytearray()
            async for chunk in resp.aiter_bytes():
                buf += chunk
                if len(buf) > limit:
                    break
            return bytes(buf[: limit + 1])

    async def _verify(self, pin, sid, inst, lat, lon, r, via, vt=None, res=None) -> DiscoveredService | Dropped:
        cached = self._manifests.get((pin.apex, sid))
        manifest: ServiceManifest | None = None
        if cached and cached[0] == inst.manifest_sha256:
            # Same digest as the last verified document: the same bytes, so no fetch; expiry still counts.
            ver = self.verifier(pin)
            if parse_time(cached[1].expires) > ver.clock() - ver.clock_skew:
                manifest = cached[1]
        if manifest is None:
            if not pin.manifest_url_ok(inst.manifest_url):
                # Never fetch from where a DNS answer points, only from the pinned registry.
                why = f"{inst.manifest_url} is not under the pinned registry's {pin.base_url}/v1/manifests/"
                return Dropped(sid, pin.apex, "bad_records", why)
            try:
                if res is not None:
                    res.manifests_fetched += 1
                doc = await self._fetch(inst.manifest_url)
            except httpx.HTTPError as e:
                return Dropped(sid, pin.apex, "fetch_failed", f"{inst.manifest_url}: {e}")
            try:
                v = self.verifier(pin).verify(doc, expected_sha256=inst.manifest_sha256, expected_service_id=sid)
            except ManifestRejected as e:
                return Dropped(sid, pin.apex, e.reason, e.message)
            manifest = v.manifest
            self._manifests[(pin.apex, sid)] = (v.digest, manifest)
        if manifest.endpoint.host != inst.host.lower():
            return Dropped(sid, pin.apex, "endpoint_mismatch", f"SRV host {inst.host} is not the manifest's endpoint")
        if not covering.coverage_meets_circle(manifest.coverage.shape(), lat, lon, r):
            return Dropped(sid, pin.apex, "out_of_range", "coverage does not meet the error circle")
        verdict = levels.coverage_verdict(manifest.coverage, vt)
        if verdict.excluded:
            return Dropped(sid, pin.apex, "other_level", verdict.reason)
        return DiscoveredService(sid, pin.apex, inst, manifest, inst.manifest_sha256, via, verdict)
