"""What several DNS tests share: a published service over a 100 m building (its covering's
cells, a fixed digest), and unbound, Debian's validating resolver, as a process."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import dns.flags
import dns.message
import dns.query
import pytest
from shapely.geometry import box

from openflame.common.processes import stop_process
from openflame.protocol import dnssd
from openflame.protocol.covering import cover_polygon
from openflame.protocol.publication import PublishedService

from .conftest import APEX

# A 100 m x 100 m building in Pittsburgh (geohash dppn...).
LAT, LON = 40.4433, -79.9436
DLAT, DLON = 100 / 111_320, 100 / (111_320 * 0.761)


def service(sid: str, lat: float = LAT, lon: float = LON, port: int = 443, version: int = 1) -> PublishedService:
    cov = cover_polygon(box(lon, lat, lon + DLON, lat + DLAT))
    digest = hashlib.sha256(f"{sid}-{version}".encode()).hexdigest()
    inst = dnssd.ServiceInstance(
        sid, f"node.{sid}.example.com", port, f"https://reg.example.org/m/{sid}", digest, version
    )
    return PublishedService(inst, cov.cells)


def unbound_binary() -> str:
    path = shutil.which("unbound") or ("/usr/sbin/unbound" if Path("/usr/sbin/unbound").exists() else None)
    if path is None:  # fail loudly: skipping would hide that DNSSEC is untested
        pytest.fail("unbound is not installed (deploy/dev-setup.sh installs the Debian package)")
    return path


def unbound_conf(conf: Path, port: int, ds: str, stubs: dict[str, int], *extra: str) -> Path:
    """Write unbound's configuration to ``conf``: validating on 127.0.0.1:``port`` with ``ds`` (the
    apex's DS record's text) as its only trust anchor, each zone of ``stubs`` a stub zone at that
    loopback port, ``extra`` server lines; its log beside it (``unbound.log``)."""
    lines = "".join(f"    {x}\n" for x in extra)
    zones = "".join(f'stub-zone:\n    name: "{o}"\n    stub-addr: 127.0.0.1@{p}\n' for o, p in stubs.items())
    conf.write_text(
        f"""server:
    interface: 127.0.0.1
    port: {port}
    do-ip6: no
    chroot: ""
    username: ""
    directory: "{conf.parent}"
    pidfile: ""
    use-syslog: no
    logfile: "{conf.with_suffix(".log")}"
    verbosity: 1
    val-log-level: 2
    do-not-query-localhost: no
    module-config: "validator iterator"
    trust-anchor: "{APEX}. IN DS {ds}"
    qname-minimisation: yes
{lines}    val-bogus-ttl: 1
{zones}"""
    )
    return conf


@dataclass
class Resolver:
    conf: Path
    port: int
    proc: subprocess.Popen | None = None

    def start(self) -> Resolver:
        self.proc = subprocess.Popen([unbound_binary(), "-d", "-c", str(self.conf)], stderr=subprocess.DEVNULL)
        end = time.monotonic() + 15
        while time.monotonic() < end:
            try:
                self.ask(APEX, "SOA", timeout=0.5)
                return self
            except Exception:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"unbound exited: {self.conf.with_suffix('.log').read_text()[-2000:]}") from None
                time.sleep(0.1)
        raise RuntimeError("unbound did not answer")

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, 5.0)

    def restart(self) -> None:  # a cold cache
        self.stop()
        self.start()

    def ask(self, name: str, rdtype: str, timeout: float = 5.0) -> dns.message.Message:
        q = dns.message.make_query(name.rstrip(".") + ".", rdtype, want_dnssec=True)
        q.flags |= dns.flags.RD
        return dns.query.udp(q, "127.0.0.1", port=self.port, timeout=timeout)
