"""DNSSEC through a real validating resolver (docs/security.md, finding 9).

unbound (Debian's package, installed by deploy/dev-setup.sh) runs with the apex's DS as its only
trust anchor and a stub zone pointing at the project's CoreDNS serving the publisher's signed
zones. A client that trusts its resolver's AD bit must get AD for everything it uses: the PTR of
a cell, the SRV and TXT of an instance (the manifest digest the trust chain hangs on), and the
denial of an empty cell; and a record changed in a zone file without re-signing must fail.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import dns.flags
import dns.message
import dns.query
import dns.rcode
import pytest

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsServer, CorefileOptions
from openflame.dns.keys import ZoneKey, generate_key
from openflame.dns.zones import ZonePublisher, shard_origin, zone_file_name
from openflame.protocol import dnssd
from openflame.protocol.dnssd import browse_name, instance_name, legacy_instance_name
from openflame.protocol.publication import PublishedSet

from .conftest import APEX, make_settings
from .helpers import Resolver, service, unbound_conf


def verdict(r: dns.message.Message) -> tuple[str, bool]:
    return dns.rcode.to_text(r.rcode()), bool(r.flags & dns.flags.AD)


@dataclass
class Env:
    zone_dir: Path
    key: ZoneKey
    server: CoreDnsServer
    resolver: Resolver


@pytest.fixture(scope="module")
def env(coredns_binary: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    base = tmp_path_factory.mktemp("unbound")
    key = generate_key(base / "keys", APEX)
    pub = ZonePublisher(base / "zones", make_settings(), [key])
    pub.publish(PublishedSet(APEX, 1, (service("lab-a"), service("museum-b", lat=-33.86, lon=151.2))))
    port, uport = free_port(), free_port()
    server = CoreDnsServer(
        CorefileOptions(base / "zones", pub.origins(), port, reload="200ms"),
        binary=coredns_binary,
        workdir=base / "run",
    ).start()
    ds = key.ds(APEX).to_text()
    conf = unbound_conf(base / "unbound.conf", uport, ds, {APEX: port}, "harden-below-nxdomain: yes")
    resolver = Resolver(conf, uport).start()
    try:
        yield Env(base / "zones", key, server, resolver)
    finally:
        resolver.stop()
        server.stop()


def test_every_name_a_client_uses_validates(env: Env):
    svc = service("lab-a")
    inst = instance_name("lab-a", APEX)
    r = env.resolver.ask(browse_name(svc.cells[0], APEX), "PTR")
    assert verdict(r) == ("NOERROR", True)
    assert {rd.target.to_text() for rrs in r.answer for rd in rrs if rrs.rdtype == 12} >= {inst + "."}
    for rdtype in ("SRV", "TXT"):
        r = env.resolver.ask(inst, rdtype)
        assert verdict(r) == ("NOERROR", True), (rdtype, r)
    txt = next(rrs for rrs in env.resolver.ask(inst, "TXT").answer if rrs.rdtype == 16)
    assert dnssd.parse_txt(list(txt[0].strings))["sha256"] == svc.instance.manifest_sha256
    # The denial of an empty cell, and of an instance that does not exist: NXDOMAIN, proven.
    assert verdict(env.resolver.ask(browse_name("u4pruyd", APEX), "PTR")) == ("NXDOMAIN", True)
    assert verdict(env.resolver.ask(instance_name("no-such-lab", APEX), "SRV")) == ("NXDOMAIN", True)
    # The apex and the other continent's shard too.
    assert verdict(env.resolver.ask(APEX, "SOA")) == ("NOERROR", True)
    assert verdict(env.resolver.ask(browse_name(service("museum-b", -33.86, 151.2).cells[0], APEX), "PTR")) == (
        "NOERROR",
        True,
    )


def test_version_1_names_are_served_insecure_not_bogus(env: Env):
    """The version-1 instance zone is delegated without DS (docs/dns.md#dnssec): a validating
    resolver answers it, without AD, exactly as secure as version 1 ever was."""
    r = env.resolver.ask(legacy_instance_name("lab-a", APEX), "SRV")
    assert verdict(r) == ("NOERROR", False)
    assert r.answer


def test_a_record_changed_without_re_signing_fails_validation(env: Env):
    """An attacker with write access to a zone file, or a bug, cannot make a resolver accept a
    record the key did not sign: the SRV's port is changed in the file and the zone reloaded."""
    inst = instance_name("lab-a", APEX)
    path = env.zone_dir / zone_file_name(shard_origin(dnssd.instance_shard("lab-a"), APEX))
    text = path.read_text()
    # The file writes the owner relative to its $ORIGIN (docs/dns.md, "Zone files").
    srv = f"\n{inst.split('.', 1)[0]}._openflame._tcp 300 IN SRV 0 0 443 "
    assert srv in text
    serial = re.search(r" SOA \S+ \S+ (\d+) ", text).group(1)
    tampered = text.replace(srv, srv.replace(" 443 ", " 4443 "))
    tampered = tampered.replace(f" {serial} ", f" {int(serial) + 1} ", 1)
    path.write_text(tampered)

    def served_port() -> int:
        q = dns.message.make_query(inst + ".", "SRV")
        r = dns.query.udp(q, "127.0.0.1", port=env.server.opts.port, timeout=2)
        return r.answer[0][0].port if r.answer else -1

    end = time.monotonic() + 10
    while served_port() != 4443:
        assert time.monotonic() < end, "CoreDNS did not reload the changed file"
        time.sleep(0.1)
    env.resolver.restart()
    assert verdict(env.resolver.ask(inst, "SRV"))[0] == "SERVFAIL"
    assert verdict(env.resolver.ask(inst, "TXT")) == ("NOERROR", True)  # the untouched record still validates


def test_empty_cells_beside_a_populated_one_are_proven_absent(env: Env):
    """An empty cell next to a populated one shares its first characters: its closest encloser is an
    empty non-terminal deep in the shard, and the wildcard there must be proven absent too. Every
    neighbour of lab-a's cell, from one to six characters in common, is NXDOMAIN with AD."""
    cell = service("lab-a").cells[0]
    neighbours = [cell[:k] + ("0" if cell[k] != "0" else "1") + "bcdefg"[: 6 - k] for k in range(1, 7)]
    assert all(len(c) == 7 and c != cell for c in neighbours)
    for c in neighbours:
        assert verdict(env.resolver.ask(browse_name(c, APEX), "PTR")) == ("NXDOMAIN", True), c
