"""End-to-end figures of a local federation (real registry, CoreDNS and node processes):

- registration -> discovery: a new service registered (signed node request) until a client with
  a cold cache discovers it through DNS, p50/p95 over ``--registrations`` services;
- discovery latency and DNS queries sent, cold and warm client cache;
- per-cycle latency of the client session over the demo walk: the whole cycle, the fan-out (the
  slowest reply), and the selector + stitcher work.

Run: ``make bench-federation`` (maps are built once and cached). Prints one JSON object and a
final summary line.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from openflame.client.discovery import Discoverer
from openflame.testbed import building as bld
from openflame.testbed.demo import Walker
from openflame.testbed.federation import DEMO_NODE_ENV, LocalFederation, build_maps, geo_of, maps_cache

SEED = 2026


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.array(xs), q))


async def registration_to_discovery(fed: LocalFederation, room: bld.Room, n: int, work: Path) -> list[float]:
    base = next(iter(fed.nodes.values()))
    lat, lon = geo_of(np.array([*room.centre, 0.0]))
    out = []
    async with httpx.AsyncClient() as http:
        for k in range(n):
            spec = base["spec"].model_copy(update={"service_id": f"bench-{k}", "name": f"bench {k}"})
            t0 = time.perf_counter()
            fed.register(base["key"], spec)
            while True:
                # A fresh client each try: no DNS or manifest cache (what a newly arriving phone sees).
                async with Discoverer(fed.client_config(work / f"c{k}"), http=http) as d:
                    res = await d.discover(lat, lon, 5.0)
                if any(s.service_id == f"bench-{k}" for s in res.services):
                    break
                if time.perf_counter() - t0 > 30:
                    raise RuntimeError(f"bench-{k} not discovered in 30 s")
                await asyncio.sleep(0.02)
            out.append(time.perf_counter() - t0)
    return out


async def discovery_cache(fed: LocalFederation, room: bld.Room, work: Path) -> dict:
    lat, lon = geo_of(np.array([*room.centre, 0.0]))
    rows = {}
    async with httpx.AsyncClient() as http, Discoverer(fed.client_config(work / "cache"), http=http) as d:
        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            res = await d.discover(lat, lon, 10.0)
            rows[label] = {
                "ms": round((time.perf_counter() - t0) * 1e3, 2),
                "dns_queries_sent": res.dns_sent,
                "names_queried": res.names_queried,
                "services": len(res.services),
            }
    return rows


async def cycles(fed: LocalFederation, walker: Walker, n: int, work: Path) -> dict:
    rows = []
    async with httpx.AsyncClient() as http, Discoverer(fed.client_config(work / "walk"), http=http) as d:
        s = fed.session(d, http, walker.next_frame)
        sel, sti = s.selector, s.stitcher
        timers = {"select": 0.0, "stitch": 0.0}

        def timed(obj, name, key):
            f = getattr(obj, name)

            def wrapper(*a, **kw):
                t = time.perf_counter()
                try:
                    return f(*a, **kw)
                finally:
                    timers[key] += time.perf_counter() - t

            setattr(obj, name, wrapper)

        for name in ("add", "score", "ranking", "best"):
            timed(sel, name, "select")
        for name in ("add", "map_from_vio", "transform"):
            timed(sti, name, "stitch")
        for _ in range(n):
            timers.update(select=0.0, stitch=0.0)
            t0 = time.perf_counter()
            rep = await s.step()
            total = time.perf_counter() - t0
            rows.append(
                {
                    "total_ms": total * 1e3,
                    "fanout_ms": max((r.elapsed_ms for r in rep.replies), default=0.0),
                    "select_ms": timers["select"] * 1e3,
                    "stitch_ms": timers["stitch"] * 1e3,
                    "rediscovered": rep.rediscovered,
                    "sent": len(rep.sent_to),
                }
            )
    out = {}
    for key in ("total_ms", "fanout_ms", "select_ms", "stitch_ms"):
        xs = [r[key] for r in rows]
        out[key] = {"p50": round(pct(xs, 50), 3), "p95": round(pct(xs, 95), 3)}
    out["cycles"] = len(rows)
    out["rediscoveries"] = sum(r["rediscovered"] for r in rows)
    out["mean_services_per_frame"] = round(statistics.mean(r["sent"] for r in rows), 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--registrations", type=int, default=20)
    ap.add_argument("--cycles", type=int, default=30)
    args = ap.parse_args()
    logging.getLogger("httpx").setLevel(logging.WARNING)
    b = bld.Building(SEED)
    with contextlib.redirect_stdout(sys.stderr):  # progress to stderr: stdout is the JSON
        maps = build_maps(b, maps_cache(SEED), "sift", SEED)
    work = Path(tempfile.mkdtemp(prefix="openflame-fedbench-"))
    with LocalFederation(work / "fed", DEMO_NODE_ENV) as fed:
        for room in b.rooms:
            fed.add_room(room, maps[room.name])
        fed.wait_published(next(iter(fed.nodes)), b.rooms[0])
        cache = asyncio.run(discovery_cache(fed, b.rooms[0], work))
        walk = asyncio.run(cycles(fed, Walker(b, SEED, 1.0), args.cycles, work))
        reg = asyncio.run(registration_to_discovery(fed, b.rooms[0], args.registrations, work))
    result = {
        "registration_to_discovery_s": {"p50": round(pct(reg, 50), 3), "p95": round(pct(reg, 95), 3), "n": len(reg)},
        "discovery": cache,
        "cycle": walk,
    }
    print(json.dumps(result, indent=1))
    c = walk
    print(
        f"summary: registration -> client discovery p50 {result['registration_to_discovery_s']['p50']:.2f} s "
        f"(p95 {result['registration_to_discovery_s']['p95']:.2f}); discovery cold {cache['cold']['ms']:.0f} ms "
        f"/{cache['cold']['dns_queries_sent']} queries, warm {cache['warm']['ms']:.1f} ms "
        f"/{cache['warm']['dns_queries_sent']}; cycle p50 {c['total_ms']['p50']:.0f} ms (fan-out "
        f"{c['fanout_ms']['p50']:.0f}, selector {c['select_ms']['p50']:.2f}, stitcher {c['stitch_ms']['p50']:.2f})"
    )


if __name__ == "__main__":
    main()
