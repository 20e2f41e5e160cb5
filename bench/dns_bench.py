"""DNS benchmark: zone rendering, CoreDNS memory and throughput, publication latency.

Run: ``.venv/bin/python bench/dns_bench.py`` (``--sizes 1000,10000`` for a quicker run;
``make bench-dns``). Prints one JSON object and a final ``summary:`` line.

- render: first publish (every zone written) and one-service republish (one shard + the instance
  zone) for 1k, 10k, 100k services, with the bytes on disk;
- CoreDNS resident memory (VmRSS) serving the largest zone set, after start and after the load;
- queries per second against it on loopback: ``dnsperf`` (Debian package) when installed, else an
  asyncio dnspython load generator; both bounded in count and time;
- publication latency: ``publish()`` returns -> the new PTR answered by CoreDNS, p50/p95 over
  ``--changes`` changes, at the CoreDNS ``reload`` interval given (the poll interval dominates).

Services are synthetic: a random point (lat -60..70, lon -180..180) and the precision-7 cells of a
100 m box around it (1 to 4 cells, what ``cover_polygon`` gives for a building), so the set is
made in seconds rather than with 100k polygon coverings.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import math
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import dns.asyncquery
import dns.message
import dns.query
import dns.rcode

from openflame.dns.coredns import CoreDnsServer, CorefileOptions, build_coredns, free_port
from openflame.dns.keys import generate_key
from openflame.dns.settings import parse_settings
from openflame.dns.zones import ZonePublisher
from openflame.protocol import geocell
from openflame.protocol.dnssd import ServiceInstance, browse_name, instance_name
from openflame.protocol.publication import PublishedService, PublishedSet

APEX = "vps.example.org"
SETTINGS = parse_settings({"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}]})
D = 100 / 111_320  # 100 m in degrees of latitude


def make_service(i: int, rng: random.Random, version: int = 1) -> PublishedService:
    lat, lon = rng.uniform(-60, 70), rng.uniform(-180, 179.99)
    dlon = D / max(0.2, abs(math.cos(math.radians(lat))))
    cells = sorted({geocell.encode(lat + a, lon + b, 7) for a in (0, D) for b in (0, dlon)})
    sid = f"svc-{i}"
    digest = hashlib.sha256(f"{sid}/{version}".encode()).hexdigest()
    inst = ServiceInstance(
        sid, f"node{i}.org{i % 997}.example.com", 443, f"https://reg.example.org/m/{sid}", digest, version
    )
    return PublishedService(inst, tuple(cells))


def dir_bytes(path: Path) -> tuple[int, int]:
    files = list(path.glob("db.*"))
    return sum(p.stat().st_size for p in files), len(files)


def bench_render(n: int, base: Path) -> tuple[dict, ZonePublisher, list[PublishedService]]:
    rng = random.Random(n)
    t = time.perf_counter()
    services = [make_service(i, rng) for i in range(n)]
    gen_s = time.perf_counter() - t
    zone_dir = base / f"zones-{n}"
    pub = ZonePublisher(zone_dir, SETTINGS)
    t = time.perf_counter()
    first = pub.publish(PublishedSet(APEX, 1, tuple(services)))
    first_s = time.perf_counter() - t
    size, files = dir_bytes(zone_dir)
    largest_shard = max(p.stat().st_size for p in zone_dir.glob("db.?.*"))
    # One service moves to a random new place with a new manifest: its old and new shard and the
    # instance zone are rewritten. Warm publisher, as in the registry.
    changes = []
    for k in range(5):
        services[k] = make_service(k, random.Random(10_000 + k), version=2)
        t = time.perf_counter()
        r = pub.publish(PublishedSet(APEX, 2 + k, tuple(services)))
        changes.append(time.perf_counter() - t)
    # A restarted publisher (cold cache) publishing the same set: compares, writes nothing.
    cold = ZonePublisher(zone_dir, SETTINGS)
    t = time.perf_counter()
    same = cold.publish(PublishedSet(APEX, 9, tuple(services)))
    cold_same_s = time.perf_counter() - t
    return (
        {
            "services": n,
            "records": sum(len(s.cells) + 2 for s in services),
            "generate_s": round(gen_s, 2),
            "first_publish_s": round(first_s, 2),
            "first_zones_written": len(first.written),
            "one_move_publish_ms_median": round(statistics.median(changes) * 1e3, 1),
            "one_move_zones_written": len(r.written),
            "cold_restart_same_set_s": round(cold_same_s, 2),
            "cold_restart_zones_written": len(same.written),
            "bytes_total": size,
            "files": files,
            "bytes_instance_zone": (zone_dir / f"db._openflame._tcp.{APEX}").stat().st_size,
            "bytes_largest_shard": largest_shard,
        },
        pub,
        services,
    )


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def qps_dnsperf(port: int, names: list[str], seconds: int, clients: int, do: bool = False) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
        f.writelines(f"{n} PTR\n" for n in names)
    cmd = ["dnsperf", "-s", "127.0.0.1", "-p", str(port), "-d", f.name, "-l", str(seconds), "-c", str(clients)]
    cmd += ["-T", "1", "-Q", "200000"]  # one sender thread; rate cap keeps the run bounded
    if do:
        cmd.append("-D")  # DNSSEC OK: CoreDNS signs every answer online
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 30).stdout
    Path(f.name).unlink()
    res: dict = {"tool": "dnsperf"}
    for line in out.splitlines():
        line = line.strip()
        if line.startswith("Queries per second:"):
            res["qps"] = round(float(line.split(":")[1]), 1)
        elif line.startswith("Queries sent:"):
            res["sent"] = int(line.split(":")[1])
        elif line.startswith("Queries lost:"):
            res["lost"] = line.split(":")[1].strip()
        elif line.startswith("Average Latency"):
            res["latency"] = line.split(":", 1)[1].strip()
    return res


async def _qps_async(
    port: int, names: list[str], seconds: float, concurrency: int, max_queries: int, do: bool = False
) -> dict:
    sent = ok = 0
    deadline = time.monotonic() + seconds

    async def worker(k: int) -> None:
        nonlocal sent, ok
        i = k
        while time.monotonic() < deadline and sent < max_queries:
            q = dns.message.make_query(names[i % len(names)], "PTR", want_dnssec=do)
            sent += 1
            try:
                r = await dns.asyncquery.udp(q, "127.0.0.1", port=port, timeout=2)
                ok += r.rcode() in (dns.rcode.NOERROR, dns.rcode.NXDOMAIN)
            except Exception:
                pass
            i += concurrency

    t = time.monotonic()
    await asyncio.gather(*(worker(k) for k in range(concurrency)))
    el = time.monotonic() - t
    return {"tool": "dnspython-asyncio", "qps": round(ok / el, 1), "sent": sent, "answered": ok}


def measure_qps(port: int, names: list[str], seconds: int, do: bool) -> dict:
    if shutil.which("dnsperf"):
        return qps_dnsperf(port, names, seconds, clients=8, do=do)
    return asyncio.run(_qps_async(port, names, seconds, 64, 500_000, do=do))


def latency(pub: ZonePublisher, services: list[PublishedService], port: int, changes: int, reload_s: float) -> dict:
    """Move one service to a new random place per change; time from the call of publish() until its
    new first cell answers. Changes arrive at random moments (a uniform pause up to one reload
    interval), as registry changes would, rather than in lock step with CoreDNS's poll ticker."""
    rng = random.Random(7)
    samples = []
    gen = 100
    for k in range(changes):
        idx = rng.randrange(len(services))
        new = make_service(idx, rng, version=3 + k)
        services[idx] = new
        gen += 1
        target = instance_name(new.instance.service_id, APEX) + "."
        q = dns.message.make_query(browse_name(new.cells[0], APEX), "PTR")
        time.sleep(rng.uniform(0, reload_s))
        t = time.perf_counter()
        pub.publish(PublishedSet(APEX, gen, tuple(services)))
        while True:
            r = dns.query.udp(q, "127.0.0.1", port=port, timeout=2)
            if any(rd.to_text() == target for rrs in r.answer for rd in rrs):
                break
            if time.perf_counter() - t > 30:
                raise RuntimeError(f"change {k} not visible after 30 s")
            time.sleep(0.005)
        samples.append(time.perf_counter() - t)
    samples.sort()
    return {
        "changes": changes,
        "p50_ms": round(samples[len(samples) // 2] * 1e3, 1),
        "p95_ms": round(samples[int(len(samples) * 0.95) - 1] * 1e3, 1),
        "max_ms": round(samples[-1] * 1e3, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1000,10000,100000")
    ap.add_argument("--qps-seconds", type=int, default=10)
    ap.add_argument("--changes", type=int, default=100)
    ap.add_argument("--latency-size", type=int, default=10000, help="services in the zone set for the latency run")
    ap.add_argument("--reload", default="1s", help="CoreDNS reload interval for the latency run")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    binary = build_coredns(log=lambda m: print(m, file=sys.stderr))
    base = Path(tempfile.mkdtemp(prefix="openflame-dns-bench-"))
    out: dict = {"bench": "dns", "coredns": str(binary), "render": []}
    try:
        pubs = {}
        for n in sizes:
            res, pub, services = bench_render(n, base)
            out["render"].append(res)
            pubs[n] = (pub, services)
            print(f"render {n}: {res['first_publish_s']} s", file=sys.stderr)

        big = max(sizes)
        pub, services = pubs[big]
        port = free_port()
        opts = CorefileOptions(zone_dir=pub.zone_dir, origins=pub.origins(), port=port, reload="1s")
        t = time.perf_counter()
        with CoreDnsServer(opts, binary=binary) as srv:
            start_s = time.perf_counter() - t
            rss_start = rss_kb(srv.proc.pid)
            rng = random.Random(3)
            names = [browse_name(rng.choice(services).cells[0], APEX) + "." for _ in range(20000)]
            names += [
                browse_name(geocell.encode(rng.uniform(-60, 70), rng.uniform(-180, 179), 7), APEX) + "."
                for _ in range(5000)
            ]  # about 20 % empty cells (NXDOMAIN)
            qps = measure_qps(port, names, args.qps_seconds, do=False)
            out["coredns"] = {
                "services": big,
                "start_to_answer_s": round(start_s, 2),
                "rss_mb_after_start": round(rss_start / 1024, 1),
                "rss_mb_after_load": round(rss_kb(srv.proc.pid) / 1024, 1),
                "qps": qps,
            }
        # The same zones signed online (dnssec plugin, Ed25519), queried with the DO bit: side by side.
        key = generate_key(base / "keys", APEX)
        port = free_port()
        opts = CorefileOptions(zone_dir=pub.zone_dir, origins=pub.origins(), port=port, reload="1s", keys=[key])
        with CoreDnsServer(opts, binary=binary) as srv:
            out["coredns_dnssec"] = {
                "services": big,
                "qps_signed_do": measure_qps(port, names, args.qps_seconds, do=True),
                "rss_mb_after_load": round(rss_kb(srv.proc.pid) / 1024, 1),
            }
        reload_s = float(args.reload[:-2]) / 1e3 if args.reload.endswith("ms") else float(args.reload.rstrip("s"))
        n_lat = args.latency_size if args.latency_size in pubs else min(sizes)
        pub, services = pubs[n_lat]
        port = free_port()
        opts = CorefileOptions(zone_dir=pub.zone_dir, origins=pub.origins(), port=port, reload=args.reload)
        with CoreDnsServer(opts, binary=binary):
            out["publication_latency"] = {
                "services": n_lat,
                "reload": args.reload,
                **latency(pub, services, port, args.changes, reload_s),
            }
    finally:
        shutil.rmtree(base, ignore_errors=True)
    print(json.dumps(out, indent=1))
    r = {x["services"]: x for x in out["render"]}
    c, lat = out["coredns"], out["publication_latency"]
    print(
        "summary: "
        + ", ".join(
            f"{n} services render {x['first_publish_s']} s / {x['bytes_total'] / 1e6:.1f} MB, "
            f"1 move {x['one_move_publish_ms_median']} ms"
            for n, x in r.items()
        )
        + f"; CoreDNS {c['services']} services RSS {c['rss_mb_after_load']} MB, {c['qps'].get('qps')} qps "
        f"(signed, DO: {out['coredns_dnssec']['qps_signed_do'].get('qps')}) "
        f"({c['qps']['tool']}); publish->visible p50 {lat['p50_ms']} ms p95 {lat['p95_ms']} ms "
        f"({lat['changes']} changes, {lat['services']} services, reload {lat['reload']})"
    )


if __name__ == "__main__":
    main()
