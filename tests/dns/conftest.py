"""Fixtures for the DNS part: a real CoreDNS on a loopback high port serving a publisher's zones."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import dns.flags
import dns.message
import dns.query
import dns.rdatatype
import pytest

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsError, CoreDnsServer, CorefileOptions, build_coredns
from openflame.dns.keys import ZoneKey, generate_key
from openflame.dns.settings import DnsSettings
from openflame.dns.zones import ZonePublisher
from openflame.protocol.publication import PublishedSet

APEX = "vps.example.org"


def make_settings(**extra) -> DnsSettings:
    data = {
        "apex": APEX,
        "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}],
        "delegations": [
            # A campus registry inside shard "d", name servers outside our apex (no glue).
            {"prefix": "dr5x", "nameservers": [{"name": "ns1.campus.example.edu"}, {"name": "ns2.campus.example.edu"}]},
            # A whole first character delegated, its name server under our apex (an address record
            # in the apex zone; inside "9" it would be glue below the cut, refused when signing).
            {"prefix": "9", "nameservers": [{"name": f"ns-9.{APEX}", "addresses": ["192.0.2.9"]}]},
        ],
        "legacy_interval": 0,  # the version-1 zone is written with every change (its own test sets one)
    }
    data.update(extra)
    return DnsSettings.from_values(data)


@pytest.fixture(scope="session")
def coredns_binary() -> Path:
    try:
        return build_coredns(log=lambda m: print(m))
    except CoreDnsError as e:  # fail loudly: skipping would hide that DNS is untested
        pytest.fail(f"CoreDNS is not available and could not be built (make setup builds it): {e}")


@dataclass
class DnsEnv:
    zone_dir: Path
    publisher: ZonePublisher
    server: CoreDnsServer
    key: ZoneKey
    port: int
    generation: int = 0

    def publish(self, services) -> object:
        self.generation += 1
        return self.publisher.publish(PublishedSet(APEX, self.generation, tuple(services)))

    def query(self, name: str, rdtype: str, dnssec: bool = False, tcp: bool = False) -> dns.message.Message:
        q = dns.message.make_query(name.rstrip(".") + ".", rdtype, want_dnssec=dnssec)
        q.flags &= ~dns.flags.RD
        send = dns.query.tcp if tcp else dns.query.udp
        return send(q, "127.0.0.1", port=self.port, timeout=2)

    def wait_for(self, check: Callable[[], bool], timeout: float = 8.0) -> None:
        """Poll until CoreDNS has reloaded (the Corefile checks each zone file every 200 ms)."""
        deadline = time.monotonic() + timeout
        while True:
            if check():
                return
            if time.monotonic() > deadline:
                raise AssertionError(
                    f"DNS did not converge within {timeout} s; CoreDNS log:\n{self.server.log_text()[-2000:]}"
                )
            time.sleep(0.05)


@pytest.fixture(scope="module")
def dns_env(coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[DnsEnv]:
    base = tmp_path_factory.mktemp("dns")
    zone_dir, key_dir = base / "zones", base / "keys"
    key = generate_key(key_dir, APEX)
    settings = make_settings()
    publisher = ZonePublisher(zone_dir, settings, [key])
    publisher.publish(PublishedSet(APEX, 0, ()))
    port = free_port()
    opts = CorefileOptions(
        zone_dir=zone_dir,
        origins=publisher.origins(),
        port=port,
        reload="200ms",
        ready_port=free_port(),
        transfer_to=["127.0.0.1"],
    )
    server = CoreDnsServer(opts, binary=coredns_binary, workdir=base / "run").start()
    try:
        yield DnsEnv(zone_dir, publisher, server, key, port)
    finally:
        server.stop()
