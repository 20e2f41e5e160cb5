"""Services with real signed manifests, published by the DNS part into a real CoreDNS: what the
client tests of this part discover (the version tests and the discovery guarantee)."""

from __future__ import annotations

import asyncio
import json
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import dns.message
import dns.query
from shapely.geometry import mapping

from openflame.client.config import ClientConfig, RegistryPin, ResolverConfig
from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsServer, CorefileOptions
from openflame.dns.zones import ZonePublisher
from openflame.protocol import covering, dnssd
from openflame.protocol.keys import KeySet, SigningKey
from openflame.protocol.manifest import ServiceManifest
from openflame.protocol.publication import PublishedService, PublishedSet
from openflame.protocol.signing import manifest_digest, sign_manifest
from openflame.protocol.timefmt import format_time
from openflame.testbed.peers import HttpServer

from .conftest import APEX, make_settings

REG = SigningKey.from_seed(b"d" * 32)


class CoreDnsPublication:
    """A manifest server, a publisher and a CoreDNS; :meth:`publish` replaces the whole set."""

    def __init__(self, base: Path, coredns_binary: Path, **settings) -> None:
        self.docs: dict[str, bytes] = {}
        self.http = HttpServer({("GET", "/v1/manifests/"): self._manifest})
        self.publisher = ZonePublisher(base / "zones", make_settings(delegations=[], **settings))
        self.generation = 0
        self.publisher.publish(PublishedSet(APEX, 0, ()))
        self.port = free_port()
        opts = CorefileOptions(base / "zones", self.publisher.origins(), self.port, reload="200ms")
        self.server = CoreDnsServer(opts, binary=coredns_binary, workdir=base / "run").start()
        self.services: dict[str, PublishedService] = {}

    def _manifest(self, handler, body):
        sid = handler.path.rsplit("/", 1)[-1]
        return (200, "application/json", self.docs[sid]) if sid in self.docs else (404, "text/plain", b"no")

    def service(self, sid: str, polygon, precision: int = covering.DEFAULT_PRECISION) -> PublishedService:
        now = datetime.now(UTC)
        domain = f"{sid}.example.org"
        m = ServiceManifest(
            service_id=sid,
            version=1,
            issued=format_time(now - timedelta(hours=1)),
            expires=format_time(now + timedelta(days=1)),
            registry=APEX,
            organization={"domain": domain, "name": sid},
            endpoint={"url": f"https://vps.{domain}/"},
            node_key={
                "keyval": {"public": SigningKey.from_seed(sid.encode().ljust(32, b"x")[:32]).public_key.public_hex}
            },
            coverage={"geometry": json.loads(json.dumps(mapping(polygon)))},
            map={"frame_id": f"{sid}-map", "metric_scale": True},
            capabilities={"apis": ["openflame-localize/1"]},
            access={"mode": "public"},
        )
        doc = sign_manifest(m, [REG])
        self.docs[sid] = doc
        inst = dnssd.ServiceInstance(
            sid, f"vps.{domain}", 443, f"{self.http.url}/v1/manifests/{sid}", manifest_digest(doc), 1
        )
        cells = covering.cover_polygon(polygon, precision).cells
        return PublishedService(inst, cells)

    def publish(self, services: list[PublishedService]) -> None:
        """Publish exactly ``services`` and wait until CoreDNS answers every one of them as given."""
        self.generation += 1
        self.services = {s.instance.service_id: s for s in services}
        self.publisher.publish(PublishedSet(APEX, self.generation, tuple(services)))
        end = time.monotonic() + 15

        def served(s: PublishedService) -> bool:
            target = self.target(s) + "."
            ptr = self.query(dnssd.browse_name(s.cells[-1], APEX), "PTR")
            txt = self.query(target, "TXT")
            digest = f"sha256={s.instance.manifest_sha256}".encode()
            return target in {rd.to_text() for rrs in ptr.answer for rd in rrs} and any(
                digest in rd.strings for rrs in txt.answer for rd in rrs
            )

        for s in services:
            while not served(s):
                assert time.monotonic() < end, f"{s.instance.service_id} not served; {self.server.log_text()[-1000:]}"
                time.sleep(0.05)

    def target(self, s: PublishedService) -> str:
        return self.publisher._entries[s.instance.service_id].target

    def query(self, name: str, rdtype: str) -> dns.message.Message:
        q = dns.message.make_query(name.rstrip(".") + ".", rdtype)
        return dns.query.udp_with_fallback(q, "127.0.0.1", port=self.port, timeout=2)[0]  # TCP when truncated

    def config(self, state: Path) -> ClientConfig:
        ks = KeySet()
        ks.add(REG.public_key)
        pin = RegistryPin(APEX, ks, url=self.http.url)
        return ClientConfig((pin,), ResolverConfig(("127.0.0.1",), self.port, 2.0), state)

    def discover(self, discoverer_cls, state: Path, lat: float, lon: float, r: float):
        async def go():
            d = discoverer_cls(self.config(state))
            try:
                return await d.discover(lat, lon, r), d
            finally:
                await d.aclose()

        return asyncio.run(go())

    def close(self) -> None:
        self.server.stop()
        self.http.close()
