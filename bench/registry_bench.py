"""Registry benchmark: registrations/s and HTTP discovery queries/s on both backends, and how
discovery latency grows from 1k to 100k registered services.

Run: ``make bench-registry`` (``--quick`` for 1k/10k only). The API runs in-process behind
Starlette's TestClient (no network hop), one client thread. Large populations are inserted in
bulk through SQL (rows as the registry writes them: covering cells, PostGIS geography), since
signing 100k manifests one by one would measure the signer, not discovery.
Prints one JSON object and a final summary line.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient
from shapely import wkt
from sqlalchemy import insert, text

from openflame.protocol import covering
from openflame.registry.api import create_app
from openflame.registry.db import migrate
from openflame.registry.models import Service, ServiceCell
from openflame.registry.settings import RegistrySettings
from openflame.registry.store import RegistryStore
from openflame.testbed.onboarding import admin, enroll, make_org, prove_domain_dns, spec
from openflame.testbed.peers import TxtDnsServer
from openflame.testbed.postgis import PostgisCluster

LAT0, LON0 = 40.44, -79.95  # a 10 km x 10 km city


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def bulk_insert(store: RegistryStore, org_id: int, start: int, n: int, rng: random.Random) -> None:
    now = time.time()
    rows, cells = [], []
    for i in range(start, start + n):
        lat, lon = LAT0 + rng.uniform(0, 0.09), LON0 + rng.uniform(0, 0.12)
        d = 0.0001
        ring = [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]
        body = spec(f"bulk-{i}", "bench.example.org")
        body["coverage"]["geometry"] = {"type": "Polygon", "coordinates": [ring]}
        spec_json = json.dumps(body)
        rows.append(
            {
                "id": i + 1,
                "service_id": f"bulk-{i}",
                "org_id": org_id,
                "spec_json": spec_json,
                "host": "vps.bulk.example.org",
                "port": 443,
                "min_lon": lon,
                "min_lat": lat,
                "max_lon": lon + d,
                "max_lat": lat + d,
                "area_m2": 90.0,
                "precision_used": 7,
                "version": 1,
                "lease_expires_at": now + 86400,
                "created_at": now,
                "updated_at": now,
                "manifest_sha256": "0" * 64,
            }
        )
        poly = f"MULTIPOLYGON((({lon} {lat},{lon + d} {lat},{lon + d} {lat + d},{lon} {lat + d},{lon} {lat})))"
        for c in covering.cover_polygon(wkt.loads(poly)).cells:
            cells.append({"service_pk": i + 1, "cell": c})
    with store.engine.begin() as conn:
        conn.execute(insert(Service), rows)
        conn.execute(insert(ServiceCell), cells)
        if store.postgis:  # the bulk rooms are boxes: their envelope is their coverage
            conn.execute(
                text(
                    "UPDATE services SET coverage_geog = ST_Multi(ST_MakeEnvelope(min_lon, min_lat, "
                    "max_lon, max_lat, 4326))::geography WHERE coverage_geog IS NULL"
                )
            )


def run_backend(name: str, url: str | None, sizes: list[int]) -> dict:
    dns = TxtDnsServer()
    tmp = Path(tempfile.mkdtemp(prefix="openflame-bench-"))
    settings = RegistrySettings(
        data_dir=tmp,
        database_url=url,
        apex="vps.bench.example",
        publisher="none",
        challenge_resolvers=[dns.address],
        debounce_seconds=0.2,
    )
    store = RegistryStore(settings)
    migrate(store.engine)
    out: dict = {"backend": name}
    with TestClient(create_app(settings, store)) as c:
        h = make_org(c, admin(store), "bench")
        prove_domain_dns(c, h, dns, "bench.example.org")
        key = enroll(c, h)
        rng = random.Random(1)
        n_reg = 200
        t = time.perf_counter()
        for i in range(n_reg):
            body = spec(
                f"reg-{i}", "bench.example.org", lat=LAT0 + rng.uniform(0, 0.09), lon=LON0 + rng.uniform(0, 0.12)
            )
            r = c.put(f"/v1/org/services/reg-{i}", json=body, headers=h, params={"node_keyid": key.keyid})
            assert r.status_code == 200, r.text
        out["registrations_per_s"] = round(n_reg / (time.perf_counter() - t), 1)
        org_id = store.org_by_slug("bench").id
        have, growth = n_reg, []
        for size in sizes:
            bulk_insert(store, org_id, have, size - have, rng)
            have = size
            lat_ms, found = [], 0
            for _ in range(300):
                lat, lon = LAT0 + rng.uniform(0, 0.09), LON0 + rng.uniform(0, 0.12)
                t = time.perf_counter()
                r = c.get("/v1/discover", params={"lat": lat, "lon": lon, "radius": 30})
                lat_ms.append((time.perf_counter() - t) * 1e3)
                found += len(r.json()["services"])
            growth.append(
                {
                    "services": size,
                    "p50_ms": round(pct(lat_ms, 0.5), 2),
                    "p95_ms": round(pct(lat_ms, 0.95), 2),
                    "qps": round(1e3 / statistics.mean(lat_ms), 1),
                    "mean_found": round(found / 300, 2),
                }
            )
        out["discovery"] = growth
        t = time.perf_counter()
        for _ in range(10):
            r = c.get("/v1/discover", params={"lat": LAT0 + 0.045, "lon": LON0 + 0.06, "radius": 2000})
        out["spatial_2km_ms"] = round((time.perf_counter() - t) * 100, 2)
        out["spatial_2km_services"] = len(r.json()["services"])
        out["spatial_2km_truncated"] = r.json()["truncated"]  # the answer is capped at `limit` (default 200)
    store.close()
    dns.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="1k and 10k services only")
    ap.add_argument("--no-postgis", action="store_true")
    args = ap.parse_args()
    sizes = [1000, 10_000] if args.quick else [1000, 10_000, 100_000]
    results = [run_backend("sqlite", None, sizes)]
    if not args.no_postgis:
        cluster = PostgisCluster()
        try:
            results.append(run_backend("postgis", cluster.new_database(), sizes))
        finally:
            cluster.stop()
    print(json.dumps({"results": results}, indent=1))
    parts = []
    for r in results:
        d = r["discovery"]
        parts.append(
            f"{r['backend']}: {r['registrations_per_s']} reg/s, discovery {d[0]['qps']} q/s at "
            f"{d[0]['services']} -> {d[-1]['qps']} q/s at {d[-1]['services']} "
            f"(p50 {d[0]['p50_ms']} -> {d[-1]['p50_ms']} ms)"
        )
    print("summary: " + "; ".join(parts))


if __name__ == "__main__":
    main()
