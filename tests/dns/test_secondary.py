"""NSD and Knot as secondaries of the publisher's zones served by ofzones: they follow NOTIFY and
AXFR through a burst of changes and then answer exactly as the primary does.

The primary is `openflame dns serve`'s Corefile (ofzones, the transfer plugin with both
secondaries in `to`: it allows their transfers and sends them NOTIFY when a zone's serial
changes). The secondaries are configured as an operator would (docs/dns.md, "A secondary with NSD
or Knot"): the zones, the primary's address for transfers and as the allowed NOTIFY source. The
publisher applies a burst of change sets (services added, moved, changed and removed, several
per second); when the burst is over every zone's serial on each secondary must reach the
primary's, and every question of the differential test's kinds gets the same answer (rcode,
flags, sections with TTLs) from the secondaries as from the primary, apart from the documented
differences between the servers (tests/dns/differential.py's `intended`).
"""

from __future__ import annotations

import random
import time
from pathlib import Path

import dns.message
import dns.query
import dns.rdatatype
import dns.zone
import pytest

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsServer, CorefileOptions
from openflame.dns.keys import generate_key
from openflame.dns.zones import ZonePublisher
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

from . import authservers
from .conftest import APEX
from .differential import ZoneSet, ask, intended, questions, services, settings, shape


def serials(port: int, origins: list[str]) -> dict[str, int | None]:
    out: dict[str, int | None] = {}
    for origin in origins:
        q = dns.message.make_query(origin + ".", dns.rdatatype.SOA)
        try:
            r = dns.query.udp(q, "127.0.0.1", port=port, timeout=1)
            out[origin] = next((rr[0].serial for rr in r.answer if rr.rdtype == dns.rdatatype.SOA), None)
        except dns.exception.Timeout:
            out[origin] = None
    return out


def moved(svc: PublishedService, rng: random.Random) -> PublishedService:
    inst = svc.instance
    digest = f"{rng.getrandbits(256):064x}"
    new = type(inst)(
        inst.service_id, inst.host, inst.port + 1, inst.manifest_url, digest, (inst.manifest_version or 0) + 1
    )
    cells = tuple(sorted({c[:-1] + rng.choice("0123456789bcdefghjkmnpqrstuvwxyz") for c in svc.cells}))
    return PublishedService(new, cells)


def test_nsd_and_knot_follow_the_primary_through_a_burst_of_changes(coredns_binary: Path, tmp_path: Path):
    missing = authservers.available()
    if missing:
        pytest.fail(f"{', '.join(missing)} not installed (deploy/dev-setup.sh installs nsd and knot)")
    key = generate_key(tmp_path / "keys", APEX)
    pub = ZonePublisher(tmp_path / "zones", settings(True), [key])
    rng = random.Random(21)
    current = {s.instance.service_id: s for s in services(40, random.Random(3))}
    pub.publish(PublishedSet(APEX, 1, tuple(current.values()), cursor=1))
    origins = pub.origins()
    ports = {"ofzones": free_port(), "nsd": free_port(), "knot": free_port()}
    opts = CorefileOptions(
        tmp_path / "zones",
        origins,
        ports["ofzones"],
        reload="100ms",
        transfer_to=[f"127.0.0.1:{ports['nsd']}", f"127.0.0.1:{ports['knot']}"],
    )
    primary = ("127.0.0.1", ports["ofzones"])
    procs = []
    try:
        procs.append(CoreDnsServer(opts, binary=coredns_binary, workdir=tmp_path / "coredns").start())
        procs.append(authservers.nsd(tmp_path / "zones", origins, ports["nsd"], tmp_path / "nsd", primary).start())
        procs.append(authservers.knot(tmp_path / "zones", origins, ports["knot"], tmp_path / "knot", primary).start())

        def caught_up(deadline: float) -> dict[str, list[str]]:
            behind: dict[str, list[str]] = {}
            while True:
                want = serials(ports["ofzones"], origins)
                behind = {
                    s: [o for o, v in serials(ports[s], origins).items() if v != want[o]] for s in ("nsd", "knot")
                }
                if not any(behind.values()) or time.monotonic() > deadline:
                    return behind
                time.sleep(0.2)

        assert caught_up(time.monotonic() + 30) == {"nsd": [], "knot": []}
        # The burst: 15 change sets, 3 to 5 services each, 0.1 to 0.3 s apart.
        cursor, changed_zones = 1, set()
        for _ in range(15):
            ids = rng.sample(sorted(current), rng.randint(3, 5))
            removed = tuple(ids[:1]) if rng.random() < 0.3 else ()
            upserts = tuple(moved(current[i], rng) for i in ids if i not in removed)
            for s in upserts:
                current[s.instance.service_id] = s
            for i in removed:
                current.pop(i)
            result = pub.apply_changes(
                PublishedChanges(APEX, cursor + 1, since=cursor, cursor=cursor + 1, upserts=upserts, removed=removed)
            )
            changed_zones |= set(result.written)
            cursor += 1
            time.sleep(rng.uniform(0.1, 0.3))
        assert len(changed_zones) >= 5
        t0 = time.monotonic()
        behind = caught_up(time.monotonic() + 30)
        print(f"secondaries current {time.monotonic() - t0:.2f} s after the burst; zones changed: {len(changed_zones)}")
        assert behind == {"nsd": [], "knot": []}, behind
        # Exactly what the primary serves: the questions of the differential test.
        owners: dict = {}
        for origin in origins:
            z = dns.zone.from_file(str(tmp_path / "zones" / f"db.{origin}"), origin, relativize=False)
            for name, node in z.nodes.items():
                owners.setdefault(name, set()).update(rds.rdtype for rds in node.rdatasets)
        zs = ZoneSet(True, tmp_path / "zones", origins, ports, owners, key, [])
        diffs, n = [], 0
        for q in questions(zs, n_owners=40):
            got = {s: shape(ask(p, q)) for s, p in ports.items()}
            n += 1
            for sec in ("nsd", "knot"):
                if got[sec] != got["ofzones"] and not intended(q, got, sec):
                    diffs.append((q, sec, got["ofzones"], got[sec]))
        for q, sec, a, b in diffs[:5]:
            keys = [k for k in set(a) | set(b) if a.get(k) != b.get(k)]
            print(f"{q}\n  primary: {[(k, a.get(k)) for k in keys]}\n  {sec}: {[(k, b.get(k)) for k in keys]}")
        assert n > 500
        assert not diffs, f"{len(diffs)} answers of the secondaries differ from the primary's"
    finally:
        for p in reversed(procs):
            p.stop()
