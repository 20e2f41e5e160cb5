"""Protocol benchmark: query cells, coverings, manifest sign/verify.

Run: ``make bench`` (or ``.venv/bin/python bench/protocol_bench.py``). Prints one JSON object
and a one-line summary. Times are medians over repeats on this machine; compare ratios
measured in the same run, not absolute numbers across machines.
"""

from __future__ import annotations

import json
import statistics
import time
from datetime import UTC, datetime

from openflame.protocol import coverage, covering
from openflame.protocol.keys import KeySet
from openflame.protocol.signing import ManifestVerifier, sign_manifest
from openflame.testbed.samples import fixed_key, room, sample_manifest


def median_ms(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t) * 1e3)
    return statistics.median(samples)


def max_radius(lat: float, cap: int = covering.DEFAULT_MAX_QUERY_CELLS) -> float:
    """Largest radius (m, to 5 m) whose query stays within the cap, over a few longitudes."""
    lo, hi = 0.0, covering.MAX_QUERY_RADIUS_M
    while hi - lo > 5:
        mid = (lo + hi) / 2
        try:
            for lon in (-79.9436, 0.00069, 151.2153, 10.40744):
                covering.query_cells(lat, lon, mid, max_cells=cap)
            lo = mid
        except covering.QueryTooLarge:
            hi = mid
    return lo


def main() -> None:
    out: dict = {"query_cells": [], "covering": [], "radius_bound_m": {}, "manifest": {}}
    for lat in (0.0, 40.4433, 60.0):
        for r in (5.0, 30.0, 100.0, 1000.0):
            # Counted without the cap, so the figure shows what a too-large circle would cost.
            plan = covering.query_cells(lat, -79.9436, r, max_cells=10**6)
            out["query_cells"].append(
                {
                    "lat": lat,
                    "radius_m": r,
                    "cells_at_p": len(plan.cells),
                    "ancestors": len(plan.ancestors),
                    "total_queries": len(plan),
                    "within_default_cap": len(plan.cells) <= covering.DEFAULT_MAX_QUERY_CELLS,
                    "ms": round(
                        median_ms(lambda lat=lat, r=r: covering.query_cells(lat, -79.9436, r, max_cells=10**6), 30), 3
                    ),
                }
            )
    for name, dx, dy in (("room_3m", 3, 3), ("building_100m", 100, 100), ("campus_1km", 1000, 1000)):
        geom = coverage.parse_coverage(room(-79.9436, 40.4433, dx, dy))
        cov = covering.cover_polygon(geom)
        out["covering"].append(
            {
                "name": name,
                "precision": cov.precision,
                "cells": len(cov.cells),
                "ms": round(median_ms(lambda geom=geom: covering.cover_polygon(geom), 30), 3),
            }
        )
    for lat in (0.0, 30.0, 45.0, 60.0, 70.0, 80.0):
        out["radius_bound_m"][str(lat)] = max_radius(lat)
    key, m = fixed_key("openflame test registry key 1"), sample_manifest()
    doc = sign_manifest(m, [key])
    ks = KeySet()
    ks.add(key.public_key)
    now = datetime(2026, 6, 2, tzinfo=UTC)

    def verify() -> None:
        ManifestVerifier(ks, clock=lambda: now).verify(doc)

    out["manifest"] = {
        "bytes": len(doc),
        "sign_ms": round(median_ms(lambda: sign_manifest(m, [key]), 500), 4),
        "verify_ms": round(median_ms(verify, 500), 4),
        "repeats": 500,
    }
    print(json.dumps(out, indent=1))
    q = {(e["lat"], e["radius_m"]): e for e in out["query_cells"]}
    print(
        f"summary: query cells @40.4N r=5/30/100/1000 m: "
        f"{'/'.join(str(q[(40.4433, r)]['total_queries']) for r in (5.0, 30.0, 100.0, 1000.0))} names "
        f"({q[(40.4433, 1000.0)]['ms']} ms at 1 km); covering room/building/campus: "
        f"{'/'.join(str(c['cells']) for c in out['covering'])} cells; "
        f"sign {out['manifest']['sign_ms']} ms, verify {out['manifest']['verify_ms']} ms (median of 500); "
        f"radius bound at 60N: {out['radius_bound_m']['60.0']:.0f} m"
    )


if __name__ == "__main__":
    main()
