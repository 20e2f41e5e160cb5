"""``openflame demo --protocol-only``: a walkthrough of the wire protocol in one process:
three organizations' rooms are covered with geohash cells, their DNS-SD records and signed
manifests are produced, and a client with a GPS fix plans its queries, matches records,
verifies manifests against the DNS digest and filters by coverage.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime, timedelta

import typer

from openflame.protocol import coverage, covering, dnssd, geocell
from openflame.protocol.keys import KeySet, SigningKey
from openflame.protocol.manifest import ServiceManifest
from openflame.protocol.signing import ManifestRejected, ManifestVerifier, manifest_digest, sign_manifest
from openflame.protocol.timefmt import format_time

APEX = "vps.demo.openflame.test"
# Three rooms side by side in one building (about 12 m x 10 m each), near 40.4433 N 79.9436 W.
ROOMS = [
    ("lab-a", "robotics.example.edu", "Robotics Lab", -79.94380),
    ("museum-b", "museum.example.org", "City Museum", -79.94366),
    ("office-c", "acme.example.com", "ACME Offices", -79.94352),
]


def _room(lon0: float) -> dict:
    lat0, dlon, dlat = 40.44330, 0.00014, 0.00009
    ring = [[lon0, lat0], [lon0 + dlon, lat0], [lon0 + dlon, lat0 + dlat], [lon0, lat0 + dlat], [lon0, lat0]]
    return {"type": "Polygon", "coordinates": [ring]}


def walkthrough(lat: float, lon: float, accuracy: float) -> None:
    say = typer.echo
    say("OpenFLAME protocol walkthrough: the wire formats of every part, in one process.\n")
    registry_key = SigningKey.generate()
    keyset = KeySet()
    keyset.add(registry_key.public_key)
    say(f"registry {APEX}: signing key {registry_key.keyid[:16]}...")
    now = datetime.now(UTC)
    zone: dict[str, list[str]] = {}
    served: dict[str, bytes] = {}
    instances: dict[str, dnssd.ServiceInstance] = {}
    for sid, domain, name, lon0 in ROOMS:
        geom_json = _room(lon0)
        cov = covering.cover_polygon(coverage.parse_coverage(geom_json))
        node_key = SigningKey.generate()
        m = ServiceManifest(
            service_id=sid,
            version=1,
            issued=format_time(now),
            expires=format_time(now + timedelta(days=1)),
            registry=APEX,
            organization={"domain": domain, "name": name},
            endpoint={"url": f"https://vps.{domain}/"},
            node_key={"keyval": {"public": node_key.public_key.public_hex}},
            coverage={"geometry": geom_json, "floors": ["2"]},
            map={"frame_id": f"{sid}-map", "metric_scale": True},
            capabilities={"apis": ["openflame-localize/1"]},
            access={"mode": "public"},
        )
        doc = sign_manifest(m, [registry_key])
        url = f"https://registry.{APEX}/v1/manifests/{sid}"
        served[url] = doc
        inst = dnssd.ServiceInstance(sid, f"vps.{domain}", 443, url, manifest_digest(doc), 1)
        instances[sid] = inst
        for owner, _ttl, rtype, rdata in dnssd.records_for_service(inst, cov.cells, APEX):
            zone.setdefault(f"{owner} {rtype}", []).append(rdata)
        say(
            f"  published {sid:9s} ({domain}): {len(cov.cells)} cells at precision {cov.precision}, "
            f"manifest {len(doc)} bytes sha256 {manifest_digest(doc)[:12]}..."
        )
    say(f"zone: {len(zone)} record sets\n")

    plan = covering.query_cells(lat, lon, accuracy)
    say(
        f"client at ({lat}, {lon}) +/- {accuracy} m queries {len(plan)} names "
        f"({len(plan.cells)} cells at precision {plan.precision} + {len(plan.ancestors)} ancestors)"
    )
    verifier = ManifestVerifier(keyset, registry=APEX)
    found: set[str] = set()
    for cell in plan.all_cells:
        for target in zone.get(f"{dnssd.browse_name(cell, APEX)} PTR", []):
            found.add(dnssd.service_id_from_instance(target, APEX))
    say(f"  PTR answers name {len(found)} services: {sorted(found)}")
    summary = []
    for sid in sorted(found):
        inst = instances[sid]
        txt = dnssd.parse_txt([s.strip('"') for s in inst.txt_text().split(" ")])
        try:
            ok = verifier.verify(served[txt["url"]], expected_sha256=txt["sha256"], expected_service_id=sid)
        except ManifestRejected as e:
            say(f"  {sid}: dropped ({e.reason})")
            continue
        near = covering.coverage_meets_circle(ok.manifest.coverage.shape(), lat, lon, accuracy)
        summary.append(
            {
                "service_id": sid,
                "domain": ok.manifest.organization.domain,
                "endpoint": ok.manifest.endpoint.url,
                "meets_error_circle": near,
            }
        )
        say(f"  {sid}: manifest verified (v{ok.manifest.version}), coverage meets the error circle: {near}")

    url = instances[ROOMS[0][0]].manifest_url
    tampered = served[url].replace(b'"Robotics Lab"', b'"Evil Lab"')
    try:
        ManifestVerifier(keyset).verify(tampered)
    except ManifestRejected as e:
        say(f"\na tampered manifest is refused: {e.reason}")
    say("\nsummary: " + json.dumps({"query_names": len(plan), "found": len(found), "verified": summary}))
    if geocell.encode(lat, lon, plan.precision) not in plan.cells:
        raise typer.Exit(1)
