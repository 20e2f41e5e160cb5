"""DNS benchmark: publication, serving near CoreDNS's own ceiling, change to answer.

Run: ``make bench-dns`` (``.venv/bin/python bench/dns_bench.py``; ``--sizes 10000`` or ``--quick``
for a shorter run). Prints one JSON object and a final ``summary:`` line. For each size (10k and
100k services) and each signing mode (unsigned; DNSSEC-signed by the publisher), in one run on
this machine:

- **publication** with the registry's path (``ZonePublisher``): the first publication (every
  zone written), one changed service handed over as a change set (a new manifest: its TXT; a
  move: its PTRs and its TXT), with the bytes rewritten, and a restarted publisher on the
  unchanged set (writes nothing), without and then with the restart state the publisher saves;
- **serving**: CoreDNS (the project's slim build, the project's Corefile) on those zones, and
  the same build on a one-record zone (the ceiling), both loaded by ``dnsperf`` (Debian package)
  with the same settings, alternately (``--qps-rounds``, the ceiling right before each deployment
  load, both servers up): queries/s, the median round's ratio and the rounds' range, lost queries
  over every round; CoreDNS's resident memory after start and after the loads against the bytes
  of the zone files;
- **answer sizes**: the wire size of the answers to 2 000 queries of the mix over TCP (DO as
  the load asks), their distribution, and how many a UDP query offering 1 232 bytes gets
  truncated (name compression: docs/dns.md);
- **change to answer**: a service moved by a change set at a random moment, until CoreDNS
  answers its new PTR, over ``--changes`` changes: p50, p95. The change runs in a thread (as in
  the registry's publication worker) and the answer is polled from the moment it is handed over.

Services are synthetic: a random point (lat -60..70, lon -180..180) and the precision-7 cells of
a 100 m box around it (1 to 4 cells, what ``cover_polygon`` gives for a building), so a set of
100k is made in seconds. The query mix: 64 % PTRs of populated cells, 16 % empty cells, 20 %
SRV/TXT of instances (the client asks for both after each PTR target).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import random
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import dns.flags
import dns.message
import dns.query

from openflame.common.processes import free_port
from openflame.dns.coredns import BACKENDS, DEFAULT_BACKEND, CoreDnsServer, CorefileOptions, build_coredns
from openflame.dns.keys import generate_key
from openflame.dns.settings import DnsSettings
from openflame.dns.signer import SignatureCache, ZoneSigner
from openflame.dns.zones import RESTART_STATE_FILE, ZONE_MARKER, ZonePublisher
from openflame.protocol import geocell
from openflame.protocol.dnssd import ServiceInstance, browse_name
from openflame.protocol.publication import PublishedChanges, PublishedService, PublishedSet

APEX = "vps.example.org"
D = 100 / 111_320  # 100 m in degrees of latitude
GOALS = {
    "qps_ratio_min": 2 / 3,
    "first_publish_s_max": 5.0,
    "one_change_ms_max": 50.0,
    "one_change_bytes_max": 1_000_000,
    "restart_s_max": 5.0,
    "change_to_answer_p95_ms_max": 1500.0,
    "rss_to_zone_bytes_max": 3.0,
}


def settings(**extra) -> DnsSettings:
    return DnsSettings.from_values(
        {"apex": APEX, "nameservers": [{"name": f"ns1.{APEX}", "addresses": ["127.0.0.1"]}], **extra}
    )


def make_service(i: int, rng: random.Random, version: int = 1) -> PublishedService:
    lat, lon = rng.uniform(-60, 70), rng.uniform(-180, 179.99)
    dlon = D / max(0.2, abs(math.cos(math.radians(lat))))
    cells = tuple(sorted({geocell.encode(lat + a, lon + b, 7) for a in (0, D) for b in (0, dlon)}))
    sid = f"svc-{i}"
    digest = hashlib.sha256(f"{sid}/{version}".encode()).hexdigest()
    inst = ServiceInstance(
        sid, f"node{i}.org{i % 997}.example.com", 443, f"https://reg.example.org/v1/manifests/{sid}", digest, version
    )
    return PublishedService(inst, cells)


def new_manifest(svc: PublishedService, version: int) -> PublishedService:
    digest = hashlib.sha256(f"{svc.instance.service_id}/{version}".encode()).hexdigest()
    return PublishedService(
        dataclasses.replace(svc.instance, manifest_sha256=digest, manifest_version=version), svc.cells
    )


def zone_bytes(zone_dir: Path) -> tuple[int, int, int]:
    sizes = [p.stat().st_size for p in zone_dir.glob("db.*")]
    return sum(sizes), len(sizes), max(sizes)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


class Run:
    """One zone set: a publisher and its services, with the cursor of the change sets."""

    def __init__(self, n: int, base: Path, signed: bool) -> None:
        self.n, self.signed = n, signed
        self.dir = base / f"zones-{n}-{'signed' if signed else 'unsigned'}"
        self.keys = [generate_key(base / f"keys-{n}-{signed}", APEX)] if signed else []
        self.settings = settings()
        rng = random.Random(n)
        self.services = [make_service(i, rng) for i in range(n)]
        self.pub = ZonePublisher(self.dir, self.settings, self.keys)
        self.cursor = 0
        self.gen = 0
        self.rng = random.Random(7)

    def change(self, svc: PublishedService):
        self.gen += 1
        self.services[int(svc.instance.service_id[4:])] = svc
        ch = PublishedChanges(APEX, self.gen, self.cursor, self.cursor + 1, (svc,))
        self.cursor += 1
        return self.pub.apply_changes(ch)


def bench_publication(run: Run, changes: int = 20) -> dict:
    t = time.perf_counter()
    first = run.pub.publish(PublishedSet(APEX, 0, tuple(run.services), cursor=0))
    first_s = time.perf_counter() - t
    total, files, largest = zone_bytes(run.dir)
    out = {
        "services": run.n,
        "signed": run.signed,
        "records": sum(2 * len(s.cells) + 4 for s in run.services),  # version-2 and version-1 records
        "first_publish_s": round(first_s, 2),
        "first_signatures": first.signatures,
        "zone_files": files,
        "zone_bytes": total,
        "largest_zone_bytes": largest,
    }
    kinds = {}
    for kind in ("new_manifest", "moved"):
        times, nbytes, nzones = [], [], []
        for k in range(changes):
            idx = run.rng.randrange(run.n)
            old = run.services[idx]
            svc = new_manifest(old, 2 + k) if kind == "new_manifest" else make_service(idx, run.rng, 100 + k)
            t = time.perf_counter()
            r = run.change(svc)
            times.append(time.perf_counter() - t)
            nbytes.append(r.bytes_written)
            nzones.append(len(r.written))
        kinds[kind] = {
            "ms_median": round(statistics.median(times) * 1e3, 1),
            "ms_max": round(max(times) * 1e3, 1),
            "bytes_median": int(statistics.median(nbytes)),
            "bytes_max": max(nbytes),
            "zones_median": statistics.median(nzones),
        }
    out["one_change"] = kinds
    t = time.perf_counter()
    flushed = run.pub.maintain(flush=True)  # the version-1 zone the changes left pending
    out["legacy_zone_flush_s"] = round(time.perf_counter() - t, 2)
    out["legacy_zone_flush_bytes"] = flushed.bytes_written if flushed else 0
    # A restarted publisher on the same set: first without the saved restart state (every zone
    # rendered and compared with the headers), then with it (the default; what the goal reads).
    (run.dir / RESTART_STATE_FILE).unlink(missing_ok=True)
    blind = ZonePublisher(run.dir, run.settings, run.keys)
    t = time.perf_counter()
    same = blind.publish(PublishedSet(APEX, run.gen, tuple(run.services), cursor=run.cursor))
    out["restart_without_saved_state_s"] = round(time.perf_counter() - t, 2)
    assert same.written == () and not blind.restarted_from_saved_state
    cold = ZonePublisher(run.dir, run.settings, run.keys)
    t = time.perf_counter()
    same = cold.publish(PublishedSet(APEX, run.gen, tuple(run.services), cursor=run.cursor))
    out["restart_same_set_s"] = round(time.perf_counter() - t, 2)
    out["restart_zones_written"] = len(same.written)
    out["restart_used_saved_state"] = cold.restarted_from_saved_state
    run.pub = cold
    return out


def dnsperf(port: int, queries: list[str], seconds: int, do: bool) -> dict:
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
        f.writelines(f"{q}\n" for q in queries)
    cmd = ["dnsperf", "-s", "127.0.0.1", "-p", str(port), "-d", f.name, "-l", str(seconds), "-c", "8", "-T", "1"]
    if do:
        cmd.append("-D")  # DNSSEC OK: answers carry their signatures
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 60).stdout
    finally:
        Path(f.name).unlink()
    res: dict = {}
    for line in out.splitlines():
        line = line.strip()
        if line.startswith("Queries per second:"):
            res["qps"] = round(float(line.split(":")[1]), 1)
        elif line.startswith("Queries sent:"):
            res["sent"] = int(line.split(":")[1])
        elif line.startswith("Queries lost:"):
            res["lost"] = int(line.split(":")[1].split()[0])
        elif line.startswith("Average Latency"):
            res["latency"] = line.split(":", 1)[1].strip()
    if "qps" not in res:
        raise RuntimeError(f"dnsperf gave no result:\n{out[-2000:]}")
    return res


class Ceiling:
    """The same CoreDNS build and Corefile shape (the same backend) on a one-record zone (SOA, NS
    and the one A record asked for; signed like the deployment when it is), under the same load."""

    def __init__(self, binary: Path, base: Path, do: bool, keys, backend: str = DEFAULT_BACKEND) -> None:
        self.do = do
        self.zdir = base / f"one-record-{backend}"
        self.zdir.mkdir(exist_ok=True)
        lines = [
            f"{APEX}. 60 IN SOA ns1.{APEX}. hostmaster.{APEX}. 1 300 60 604800 60",
            f"{APEX}. 3600 IN NS ns1.{APEX}.",
            f"ns1.{APEX}. 3600 IN A 127.0.0.1",
        ]
        if keys:
            lines += ZoneSigner(keys).sign(APEX, lines, SignatureCache()).lines
        header = f"{ZONE_MARKER} {APEX}: one record, for the ceiling\n"  # ofzones serves marked files only
        (self.zdir / f"db.{APEX}").write_text(header + f"$ORIGIN {APEX}.\n" + "\n".join(lines) + "\n")
        self.port = free_port()
        opts = CorefileOptions(self.zdir, [APEX], self.port, reload="1s", backend=backend)
        self.srv = CoreDnsServer(opts, binary=binary, workdir=base / f"run-one-{backend}")

    def __enter__(self) -> Ceiling:
        self.srv.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.srv.__exit__(*exc)
        shutil.rmtree(self.zdir, ignore_errors=True)

    def measure(self, seconds: int) -> dict:
        res = dnsperf(self.port, [f"ns1.{APEX}. A"], seconds, self.do)
        res["rss_mb_after_load"] = round(rss_kb(self.srv.proc.pid) / 1024, 1)
        return res


def query_mix(run: Run) -> list[str]:
    rng = random.Random(3)
    out = []
    for _ in range(20_000):
        x = rng.random()
        svc = rng.choice(run.services)
        if x < 0.64:
            out.append(f"{browse_name(rng.choice(svc.cells), APEX)}. PTR")
        elif x < 0.80:
            cell = geocell.encode(rng.uniform(-60, 70), rng.uniform(-180, 179), 7)
            out.append(f"{browse_name(cell, APEX)}. PTR")
        else:
            target = run.pub._entries[svc.instance.service_id].target
            out.append(f"{target}. {'SRV' if x < 0.9 else 'TXT'}")
    return out


def change_to_answer(run: Run, port: int, changes: int, seed: int = 11) -> dict:
    """A service moved by a change set at a random moment (not in step with CoreDNS's 1 s
    check), until CoreDNS answers its new PTR. The change runs in a thread, as in the registry's
    publication worker, and the answer is polled from the moment it is handed over: a change whose
    publication goes on after its own zones are in place (a version-1 zone that came due) is
    answered as soon as CoreDNS has loaded them. Each backend gets its own seed, so a later one
    never finds its moves already in the zones."""
    rng = random.Random(seed)
    samples, publish_ms, served = [], [], []
    for k in range(changes):
        idx = rng.randrange(run.n)
        svc = make_service(idx, rng, 1000 + 1000 * seed + k)
        q = dns.message.make_query(browse_name(svc.cells[0], APEX), "PTR")
        target = run.pub._entries[svc.instance.service_id].target + "."  # the id's shard: unchanged by a move
        time.sleep(rng.uniform(0, 1.0))
        returned: list[float] = []
        failed: list[BaseException] = []

        def publish(svc=svc, returned=returned, failed=failed) -> None:
            try:
                run.change(svc)
            except BaseException as e:  # reported by the main thread
                failed.append(e)
            returned.append(time.perf_counter())

        t = time.perf_counter()
        worker = threading.Thread(target=publish)
        worker.start()
        while True:
            r = dns.query.udp_with_fallback(q, "127.0.0.1", port=port, timeout=2)[0]
            if any(rd.to_text() == target for rrs in r.answer for rd in rrs):
                break
            if failed:
                raise RuntimeError(f"change {k} failed: {failed[0]}")
            if time.perf_counter() - t > 30:
                raise RuntimeError(f"change {k} not answered after 30 s")
            time.sleep(0.005)
        answered = time.perf_counter()
        worker.join()
        if failed:
            raise RuntimeError(f"change {k} failed: {failed[0]}")
        samples.append(answered - t)
        publish_ms.append((returned[0] - t) * 1e3)
        served.append(max(0.0, answered - returned[0]))
    samples.sort()
    served.sort()
    return {
        "changes": changes,
        "p50_ms": round(samples[len(samples) // 2] * 1e3, 1),
        "p95_ms": round(samples[max(0, math.ceil(len(samples) * 0.95) - 1)] * 1e3, 1),
        "max_ms": round(samples[-1] * 1e3, 1),
        "publish_ms_median": round(statistics.median(publish_ms), 1),
        "publish_ms_max": round(max(publish_ms), 1),  # a change that also wrote the version-1 zone
        # from the publisher's return to the answer (0 when answered before it returned)
        "written_to_answer_p95_ms": round(served[max(0, math.ceil(len(served) * 0.95) - 1)] * 1e3, 1),
    }


def tcp_wire(port: int, wire: bytes) -> bytes:
    """One query over TCP; the answer's bytes as the server wrote them."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(len(wire).to_bytes(2, "big") + wire)
        buf = b""
        while len(buf) < 2 or len(buf) < 2 + int.from_bytes(buf[:2], "big"):
            chunk = s.recv(65536)
            if not chunk:
                raise RuntimeError("the server closed the connection mid-answer")
            buf += chunk
    return buf[2:]


def answer_sizes(port: int, queries: list[str], do: bool, n: int = 2000) -> dict:
    """Wire sizes of the answers to the first ``n`` queries of the mix, asked over TCP (nothing
    left out) with EDNS 4096 and DO as the load asks: the distribution, how many would not fit
    UDP at 512 and at 1 232 bytes, and how many a UDP query offering 1 232 bytes gets truncated."""
    sizes, tc_1232 = [], 0
    for line in queries[:n]:
        name, rdtype = line.split()
        q = dns.message.make_query(name, rdtype, want_dnssec=do, use_edns=0, payload=4096)
        sizes.append(len(tcp_wire(port, q.to_wire())))  # the server's bytes (to_wire() would re-pack)
        q = dns.message.make_query(name, rdtype, want_dnssec=do, use_edns=0, payload=1232)
        r = dns.query.udp(q, "127.0.0.1", port=port, timeout=5)
        tc_1232 += bool(r.flags & dns.flags.TC)
    sizes.sort()
    return {
        "answers": len(sizes),
        "bytes_mean": round(statistics.fmean(sizes), 1),
        "bytes_p50": sizes[len(sizes) // 2],
        "bytes_p95": sizes[int(len(sizes) * 0.95)],
        "bytes_max": sizes[-1],
        "over_512": sum(x > 512 for x in sizes),
        "over_1232": sum(x > 1232 for x in sizes),
        "udp_1232_truncated": tc_1232,
    }


def bench_serving(
    run: Run,
    binary: Path,
    base: Path,
    seconds: int,
    changes: int,
    gogc: str | None,
    backend: str = DEFAULT_BACKEND,
    rounds: int = 3,
) -> dict:
    """Queries/s of the deployment against the ceiling, measured alternately ``rounds`` times (the
    ceiling right before each deployment load): the ratio is the median of the rounds' ratios, so
    one slow moment of this shared machine moves one round, not the result."""
    out: dict = {"backend": backend}
    port = free_port()
    env = dict(os.environ, **({"GOGC": gogc} if gogc else {}))
    opts = CorefileOptions(run.dir, run.pub.origins(), port, reload="1s", backend=backend)
    queries = query_mix(run)
    with Ceiling(binary, base, run.signed, run.keys, backend) as top:
        t = time.perf_counter()
        srv = CoreDnsServer(opts, binary=binary, workdir=base / f"run-{run.n}-{run.signed}-{backend}", env=env)
        with srv.start(timeout=300):  # the file backend takes 20 s and more to load 100k signed
            out["start_to_answer_s"] = round(time.perf_counter() - t, 2)
            out["rss_mb_after_start"] = round(rss_kb(srv.proc.pid) / 1024, 1)
            out["answer_sizes"] = answer_sizes(port, queries, run.signed)
            pairs = []
            for _ in range(rounds):
                c = top.measure(seconds)
                d = dnsperf(port, queries, seconds, run.signed)
                pairs.append({"ceiling": c, "load": d, "ratio": round(d["qps"] / c["qps"], 3)})
            mid = sorted(pairs, key=lambda p: p["ratio"])[(len(pairs) - 1) // 2]  # the median (lower) round
            out["rounds"] = pairs
            out["ceiling"], out["load"] = dict(mid["ceiling"]), dict(mid["load"])
            # Lost queries over every round (the deployment's: what the goal reads; the ceiling's beside).
            out["lost_all_rounds"] = sum(p["load"].get("lost", 1) for p in pairs)
            out["ceiling_lost_all_rounds"] = sum(p["ceiling"].get("lost", 1) for p in pairs)
            out["qps_ratio"] = mid["ratio"]
            out["qps_ratio_min_max"] = [min(p["ratio"] for p in pairs), max(p["ratio"] for p in pairs)]
            rss = rss_kb(srv.proc.pid)
            out["rss_mb_after_load"] = round(rss / 1024, 1)
            total, _, _ = zone_bytes(run.dir)
            out["rss_to_zone_bytes"] = round(rss * 1024 / total, 2)
            out["change_to_answer"] = change_to_answer(run, port, changes, seed=11 + BACKENDS.index(backend))
    return out


def verdict(res: dict) -> dict:
    s, p = res["serving"], res["publication"]
    worst = p["one_change"]["moved"]
    return {
        "qps_ratio": s["qps_ratio"] >= GOALS["qps_ratio_min"] and s["lost_all_rounds"] == 0,
        "first_publish": p["first_publish_s"] < GOALS["first_publish_s_max"],
        "one_change": worst["ms_median"] < GOALS["one_change_ms_max"]
        and worst["bytes_median"] < GOALS["one_change_bytes_max"],
        "restart": p["restart_same_set_s"] < GOALS["restart_s_max"],
        "change_to_answer": s["change_to_answer"]["p95_ms"] < GOALS["change_to_answer_p95_ms_max"],
        "rss": s["rss_to_zone_bytes"] <= GOALS["rss_to_zone_bytes_max"],
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="10000,100000")
    ap.add_argument("--signing", default="off,on", help="off, on or both (off,on)")
    ap.add_argument("--qps-seconds", type=int, default=5, help="seconds of each dnsperf load")
    ap.add_argument(
        "--qps-rounds",
        type=int,
        default=3,
        help="ceiling and deployment loads, alternately; the median round's ratio counts "
        "(with an even number, the lower of the two middle rounds)",
    )
    ap.add_argument("--changes", type=int, default=100, help="changes for change-to-answer")
    ap.add_argument("--gogc", default=None, help="GOGC for the CoreDNS under test (default: the project's, 50)")
    ap.add_argument("--quick", action="store_true", help="10k only, two rounds of 3 s loads, 20 changes")
    ap.add_argument(
        "--backends",
        default=",".join(BACKENDS),
        help="serving backends measured side by side; the first is judged against the goals "
        f"(default {','.join(BACKENDS)}; the others' change to answer over at most 20 changes)",
    )
    args = ap.parse_args()
    backends = args.backends.split(",")
    if not set(backends) <= set(BACKENDS):
        sys.exit(f"--backends: known backends are {', '.join(BACKENDS)}")
    if args.qps_rounds < 1 or args.qps_seconds < 1:
        sys.exit("--qps-rounds and --qps-seconds must be at least 1")
    if args.quick:
        args.sizes, args.qps_seconds, args.qps_rounds, args.changes = "10000", 3, 2, 20
    if not shutil.which("dnsperf"):
        sys.exit("dnsperf is missing: deploy/dev-setup.sh installs it (Debian package dnsperf)")
    binary = build_coredns(log=lambda m: print(m, file=sys.stderr))
    base = Path(tempfile.mkdtemp(prefix="openflame-dns-bench-"))
    out: dict = {
        "bench": "dns",
        "coredns": str(binary),
        "cpus": os.cpu_count(),
        "loadavg_start": loadavg(),
        "goals": GOALS,
        "runs": [],
    }
    try:
        for n in [int(x) for x in args.sizes.split(",")]:
            for signed in [m == "on" for m in args.signing.split(",")]:
                print(f"{n} services, {'signed' if signed else 'unsigned'} ...", file=sys.stderr)
                run = Run(n, base, signed)
                res = {"services": n, "signed": signed, "publication": bench_publication(run)}
                res["serving"] = bench_serving(
                    run, binary, base, args.qps_seconds, args.changes, args.gogc, backends[0], args.qps_rounds
                )
                print(json.dumps({"services": n, "signed": signed, "serving": res["serving"]}), file=sys.stderr)
                res["other_backends"] = {
                    b: bench_serving(
                        run, binary, base, args.qps_seconds, min(20, args.changes), args.gogc, b, args.qps_rounds
                    )
                    for b in backends[1:]
                }
                res["goals_met"] = verdict(res)
                out["runs"].append(res)
                print(json.dumps(res), file=sys.stderr)
                shutil.rmtree(run.dir, ignore_errors=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    out["loadavg_end"] = loadavg()
    print(json.dumps(out, indent=1))
    parts = []
    for r in out["runs"]:
        p, s, g = r["publication"], r["serving"], r["goals_met"]
        mv, nm = p["one_change"]["moved"], p["one_change"]["new_manifest"]
        c = s["change_to_answer"]

        def ok(k: str, g: dict = g) -> str:
            return "" if g[k] else "(!)"

        parts.append(
            f"{r['services'] // 1000}k {'signed' if r['signed'] else 'unsigned'}: "
            f"qps {s['load']['qps']:.0f} = {s['qps_ratio']:.2f} of ceiling {s['ceiling']['qps']:.0f} "
            f"(rounds {s['qps_ratio_min_max'][0]:.2f}-{s['qps_ratio_min_max'][1]:.2f}), "
            f"lost {s['lost_all_rounds']}{ok('qps_ratio')}; first {p['first_publish_s']} s{ok('first_publish')}; "
            f"one change {mv['ms_median']} ms/{mv['bytes_median'] // 1000} KB moved, "
            f"{nm['ms_median']} ms/{nm['bytes_median'] // 1000} KB new manifest{ok('one_change')}; "
            f"restart {p['restart_same_set_s']} s{ok('restart')} "
            f"(without the saved state {p['restart_without_saved_state_s']} s); "
            f"change->answer p50 {c['p50_ms']:.0f} p95 {c['p95_ms']:.0f} ms{ok('change_to_answer')}; "
            f"RSS {s['rss_mb_after_load']:.0f} MB = {s['rss_to_zone_bytes']}x zones "
            f"{p['zone_bytes'] / 1e6:.1f} MB{ok('rss')}; answers {s['answer_sizes']['bytes_mean']:.0f} B mean, "
            f"p95 {s['answer_sizes']['bytes_p95']}, max {s['answer_sizes']['bytes_max']}, "
            f"{s['answer_sizes']['udp_1232_truncated']} of {s['answer_sizes']['answers']} TC at 1232 [{s['backend']}]"
            + "".join(
                f"; {b}: qps {o['load']['qps']:.0f} = {o['qps_ratio']:.2f} of {o['ceiling']['qps']:.0f}, "
                f"RSS {o['rss_to_zone_bytes']}x, change->answer p95 {o['change_to_answer']['p95_ms']:.0f} ms"
                for b, o in r["other_backends"].items()
            )
        )
    print("summary: " + " | ".join(parts) + f" ((!) = goal not met; load {out['loadavg_start'][0]:.1f})")


if __name__ == "__main__":
    main()
