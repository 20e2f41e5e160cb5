"""The DNS level hint (docs/protocol.md section 6.1), measured for the decision in docs/decisions.md.

For each TXT variant (no hint, ``alt=`` only, ``lvl=`` only, both; and for scale a per-level list,
the rejected alternative) of a service with a 60-character manifest URL: the TXT rdata bytes and
the whole UDP answer to a TXT query, as a real UDP DNS server (openflame.testbed.peers.DnsServer)
sends it. Then discovery on openflame.testbed.floors fixtures, with and without the hint: the
two-floor building (a fix on the ground floor, with altitude) and a ten-storey tower (one service
per floor, a fix on floor 4): manifests fetched, manifest bytes fetched, DNS queries, services
kept. Prints one JSON object and a one-line summary.

    .venv/bin/python bench/levels_bench.py
"""

from __future__ import annotations

import asyncio
import json
import tempfile
from pathlib import Path

import dns.message
import dns.query

from openflame.client.discovery import Discoverer
from openflame.client.policy import Policy
from openflame.protocol import dnssd, levels
from openflame.testbed.floors import EYE_M, GROUND_ALT_M, STOREY_M, TwoFloors, geo_of
from openflame.testbed.peers import DnsServer

APEX = "vps.example.org"


def txt_sizes() -> dict:
    url = "https://registry.vps.example.org/v1/manifests/gates-ground-floor"
    base = dict(service_id="gates-ground-floor", host="vps.gates.example.edu", port=443, manifest_url=url,
                manifest_sha256="9e" * 32, manifest_version=12)  # fmt: skip
    two = dnssd.LevelHint(280.0, 287.0, "wgs84-ellipsoid", "cmu-gates", 0, 1)
    variants = {
        "none": None,
        "alt": dnssd.LevelHint(280.0, 287.0),
        "lvl": dnssd.LevelHint(building="cmu-gates", ordinal_lo=0, ordinal_hi=1),
        "alt+lvl": two,
        "alt+lvl, geoid, 64-char building id": dnssd.LevelHint(250.0, 290.5, "egm96-geoid", "b" * 64, -2, 10),
    }
    out = {}
    for name, hint in variants.items():
        inst = dnssd.ServiceInstance(**base, level_hint=hint)
        recs = dnssd.records_for_service(inst, ["dppnhf6"], APEX)
        srv = DnsServer(APEX, recs)
        try:
            owner = dnssd.instance_name(inst.service_id, APEX)
            q = dns.message.make_query(owner + ".", "TXT")
            wire = dns.query.udp(q, "127.0.0.1", port=srv.port, timeout=2, ignore_unexpected=True)
            rdata = wire.answer[0][0]
            out[name] = {
                "txt_strings": [s.decode() for s in rdata.strings],
                "txt_rdata_bytes": len(rdata.to_wire()),
                "answer_bytes": len(wire.to_wire()),
            }
        finally:
            srv.close()
    # The rejected alternative: every level in TXT ("l<ordinal>=<min>:<max>"), 64 levels.
    per_level = [f"l{i}={280.0 + 3.5 * i:.1f}:{283.5 + 3.5 * i:.1f}" for i in range(64)]
    out["per-level list, 64 levels (rejected)"] = {
        "txt_strings": len(per_level),
        "txt_rdata_bytes": out["none"]["txt_rdata_bytes"] + sum(len(s) + 1 for s in per_level),
    }
    return out


def discovery(services: dict[str, int], fix_ordinal: int, hint: bool) -> dict:
    f = TwoFloors(hint=hint, services=services)
    try:
        lat, lon = geo_of([15.0, 10.0, 0.0])
        alt = GROUND_ALT_M + STOREY_M * fix_ordinal + EYE_M

        async def go():
            with tempfile.TemporaryDirectory() as tmp:
                async with Discoverer(f.config(Path(tmp))) as d:
                    return await d.discover(lat, lon, 5.0, Policy(https_only=False), vertical=levels.Vertical(alt, 0.5))

        res = asyncio.run(go())
        fetched = sum(f.manifest_gets.values())
        return {
            "services": len(services),
            "kept": [s.service_id for s in res.services],
            "manifests_fetched": fetched,
            "manifest_bytes_fetched": sum(len(f.docs[sid]) * n for sid, n in f.manifest_gets.items()),
            "dns_queries": res.dns_sent,
            "dropped_by_hint": sum(
                1 for x in res.dropped if x.reason == "other_level" and "DNS level hint" in x.message
            ),
        }
    finally:
        f.close()


def main() -> None:
    out: dict = {"txt": txt_sizes(), "discovery": {}}
    fixtures = {
        "two floors, fix on the ground floor": ({"ground": 0, "upstairs": 1}, 0),
        "ten storeys, fix on floor 4": ({f"floor-{i}": i for i in range(10)}, 4),
    }
    for name, (services, ordinal) in fixtures.items():
        out["discovery"][name] = {h: discovery(services, ordinal, h == "hint") for h in ("no hint", "hint")}
    print(json.dumps(out, indent=1))
    t = out["txt"]
    d2, d10 = out["discovery"].values()
    print(
        f"summary: TXT answer {t['none']['answer_bytes']} B without the hint, {t['alt+lvl']['answer_bytes']} B with "
        f"alt+lvl (+{t['alt+lvl']['answer_bytes'] - t['none']['answer_bytes']} B); manifests fetched, no hint -> hint: "
        f"two floors {d2['no hint']['manifests_fetched']} -> {d2['hint']['manifests_fetched']}, "
        f"ten storeys {d10['no hint']['manifests_fetched']} -> {d10['hint']['manifests_fetched']} "
        f"({d10['no hint']['manifest_bytes_fetched']} -> {d10['hint']['manifest_bytes_fetched']} B)"
    )


if __name__ == "__main__":
    main()
