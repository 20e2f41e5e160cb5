"""NSD and Knot (Debian's packages) as unprivileged-style foreground processes on loopback ports,
each with its own configuration and state in a temporary directory: the authoritative servers
that `ofzones` is compared with (tests/dns/test_differential.py) and that follow it as
secondaries (tests/dns/test_secondary.py).

The configurations are what an operator writes (nsd.conf(5), Knot's reference manual): every
publisher zone file served as it is, or, as a secondary, the zones transferred from a primary
that sends NOTIFY. Nothing is changed from the packages' defaults that would change answers,
except NSD's `minimal-responses: yes` (the default `no` adds the apex NS to the authority section
of positive answers; ofzones and Knot leave it out: docs/dns.md, "Answers compared with NSD and
Knot").
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from openflame.dns.coredns import ServerProcess, answers_soa

NSD = shutil.which("nsd") or "/usr/sbin/nsd"
KNOTD = shutil.which("knotd") or "/usr/sbin/knotd"


def available() -> list[str]:
    """The servers missing on this machine (deploy/dev-setup.sh installs them)."""
    return [name for name, path in (("nsd", NSD), ("knotd", KNOTD)) if not Path(path).is_file()]


@dataclass
class AuthServer(ServerProcess):
    """NSD or Knot in the foreground; start() waits until it answers the SOA of ``probe``."""

    name: str
    port: int
    workdir: Path
    cmd: list[str]
    probe: str  # a zone to ask the SOA of until it answers
    proc: subprocess.Popen | None = None
    log_path: Path = field(init=False)

    def __post_init__(self) -> None:
        self.log_path = self.workdir / f"{self.name}.log"

    def start(self, timeout: float = 30.0) -> AuthServer:
        self._launch(self.cmd, self.workdir, lambda: self.answers(self.probe), timeout)
        return self

    def answers(self, zone: str) -> bool:
        return answers_soa(zone, "127.0.0.1", self.port)

    def stop(self) -> None:
        self._terminate(timeout=10)


def nsd(
    zone_dir: Path,
    origins: list[str],
    port: int,
    workdir: Path,
    primary: tuple[str, int] | None = None,
) -> AuthServer:
    """NSD serving ``db.<origin>`` of zone_dir, or (primary given) a secondary of those zones
    that takes NOTIFY from the primary and transfers with AXFR (nsd.conf(5): allow-notify,
    request-xfr)."""
    workdir.mkdir(parents=True, exist_ok=True)
    lines = [
        "server:",
        f"    ip-address: 127.0.0.1@{port}",
        "    server-count: 1",
        '    username: ""',
        '    chroot: ""',
        f'    zonesdir: "{zone_dir}"',
        f'    pidfile: "{workdir}/nsd.pid"',
        '    database: ""',
        f'    zonelistfile: "{workdir}/zone.list"',
        f'    xfrdfile: "{workdir}/xfrd.state"',
        f'    xfrdir: "{workdir}"',
        "    verbosity: 1",
        "    minimal-responses: yes",
        "    zonefiles-write: 0",
        "    xfrd-reload-timeout: 0",
        "remote-control:",
        "    control-enable: no",
    ]
    for origin in origins:
        lines += ["zone:", f"    name: {origin}"]
        if primary is None:
            lines.append(f'    zonefile: "{zone_dir}/db.{origin}"')
        else:
            host, pport = primary
            lines += [
                f'    zonefile: "{workdir}/sec.{origin}"',
                f"    allow-notify: {host} NOKEY",
                f"    request-xfr: AXFR {host}@{pport} NOKEY",
            ]
    conf = workdir / "nsd.conf"
    conf.write_text("\n".join(lines) + "\n")
    probe = origins[0] if primary is None else origins[-1]
    return AuthServer("nsd", port, workdir, [NSD, "-d", "-c", str(conf)], probe)


def knot(
    zone_dir: Path,
    origins: list[str],
    port: int,
    workdir: Path,
    primary: tuple[str, int] | None = None,
) -> AuthServer:
    """Knot serving ``db.<origin>`` of zone_dir (pre-signed, as it is: no signing, no journal),
    or (primary given) a secondary of those zones (Knot's reference: remote, acl, master)."""
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "db").mkdir(exist_ok=True)
    lines = [
        "server:",
        f'    rundir: "{workdir}"',
        f"    listen: 127.0.0.1@{port}",
        "    udp-workers: 1",
        "    tcp-workers: 1",
        "    background-workers: 1",
        "log:",
        "  - target: stderr",
        "    any: warning",
        "database:",
        f'    storage: "{workdir}/db"',
    ]
    if primary is not None:
        host, pport = primary
        lines += [
            "remote:",
            "  - id: primary",
            f"    address: {host}@{pport}",
            "acl:",
            "  - id: notify_from_primary",
            f"    address: {host}",
            "    action: notify",
        ]
    lines += [
        "template:",
        "  - id: default",
        f'    storage: "{zone_dir if primary is None else workdir}"',
        f'    file: "{"db" if primary is None else "sec"}.%s"',
        "    semantic-checks: off",
        "    zonefile-sync: -1",
        "    zonefile-load: whole",
        "    journal-content: none",
    ]
    if primary is not None:
        lines += ["    master: primary", "    acl: notify_from_primary"]
    lines.append("zone:")
    lines += [f"  - domain: {origin}" for origin in origins]
    conf = workdir / "knot.conf"
    conf.write_text("\n".join(lines) + "\n")
    probe = origins[0] if primary is None else origins[-1]
    return AuthServer("knot", port, workdir, [KNOTD, "-c", str(conf)], probe)
