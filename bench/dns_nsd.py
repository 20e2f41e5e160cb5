"""NSD (Debian package ``nsd``, not installed by the set-up) on the zone files the publisher
writes, against NSD on a one-record zone: the evidence for docs/dns.md's note on another
authoritative server. Same services, query mix and dnsperf settings as ``bench/dns_bench.py``.
NSD's response rate limiting (on by default: 200 answers/s per name and source) is turned off,
as CoreDNS has none.

Run: ``apt-get install nsd`` then ``.venv/bin/python bench/dns_nsd.py [--services 100000]``.
Prints one JSON object and a final ``summary:`` line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import dns.exception
import dns.message
import dns.query

sys.path.insert(0, str(Path(__file__).parent))
import dns_bench as bb

from openflame.common.processes import free_port
from openflame.protocol.publication import PublishedSet


def start_nsd(base: Path, zone_dir: Path, origins: list[str], tag: str) -> tuple[subprocess.Popen, int, float]:
    port = free_port()
    conf = base / f"nsd-{tag}.conf"
    head = (
        f'server:\n  ip-address: 127.0.0.1\n  port: {port}\n  username: ""\n  chroot: ""\n'
        f'  zonesdir: "{zone_dir}"\n  database: ""\n  zonelistfile: "{base}/zl-{tag}"\n'
        f'  pidfile: "{base}/nsd-{tag}.pid"\n  xfrdfile: "{base}/xfrd-{tag}"\n  logfile: "{base}/nsd-{tag}.log"\n'
        "  server-count: 2\n  verbosity: 0\n  rrl-ratelimit: 0\nremote-control:\n  control-enable: no\n"
    )
    conf.write_text(head + "".join(f"zone:\n  name: {o}\n  zonefile: db.{o}\n" for o in origins))
    proc = subprocess.Popen(["nsd", "-d", "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while True:
        try:
            q = dns.message.make_query(bb.APEX + ".", "SOA")
            if dns.query.udp(q, "127.0.0.1", port=port, timeout=0.5).answer:
                return proc, port, time.time() - t0
        except (OSError, dns.exception.DNSException):
            pass
        if proc.poll() is not None or time.time() - t0 > 120:
            raise RuntimeError(f"nsd did not start: {(base / f'nsd-{tag}.log').read_text()[-2000:]}")
        time.sleep(0.2)


def rss_tree_kb(pid: int) -> int:
    kids = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return sum(bb.rss_kb(p) for p in [pid, *map(int, kids)])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--services", default="10000,100000")
    ap.add_argument("--seconds", type=int, default=8)
    args = ap.parse_args()
    if not shutil.which("nsd"):
        sys.exit("nsd is not installed (apt-get install nsd)")
    base = Path(tempfile.mkdtemp(prefix="openflame-dns-nsd-"))
    out: dict = {"bench": "dns-nsd", "loadavg_start": bb.loadavg(), "runs": []}
    try:
        one = base / "one"
        one.mkdir()
        a = bb.APEX
        (one / f"db.{a}").write_text(
            f"$ORIGIN {a}.\n{a}. 60 IN SOA ns1.{a}. h.{a}. 1 300 60 604800 60\n{a}. 3600 IN NS ns1.{a}.\n"
            f"ns1.{a}. 3600 IN A 127.0.0.1\n"
        )
        for n in [int(x) for x in args.services.split(",")]:
            run = bb.Run(n, base, False)
            run.pub.publish(PublishedSet(bb.APEX, 0, tuple(run.services), cursor=0))
            queries = bb.query_mix(run)
            p1, port1, _ = start_nsd(base, one, [bb.APEX], f"one-{n}")
            ceiling = bb.dnsperf(port1, [f"ns1.{bb.APEX}. A"], args.seconds, False)
            p1.terminate()
            p1.wait()
            p2, port2, start_s = start_nsd(base, run.dir, run.pub.origins(), f"dep-{n}")
            load = bb.dnsperf(port2, queries, args.seconds, False)
            rss = rss_tree_kb(p2.pid)
            p2.terminate()
            p2.wait()
            total = bb.zone_bytes(run.dir)[0]
            r = {
                "services": n,
                "ceiling_qps": ceiling["qps"],
                "qps": load["qps"],
                "lost": load.get("lost"),
                "ratio": round(load["qps"] / ceiling["qps"], 3),
                "start_s": round(start_s, 1),
                "rss_mb": round(rss / 1024, 1),
                "rss_to_zone_bytes": round(rss * 1024 / total, 2),
                "zone_bytes": total,
            }
            out["runs"].append(r)
            shutil.rmtree(run.dir, ignore_errors=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    out["loadavg_end"] = bb.loadavg()
    print(json.dumps(out, indent=1))
    print(
        "summary: NSD "
        + "; ".join(
            f"{r['services'] // 1000}k services {r['qps']:.0f} qps = {r['ratio']} of its one-record "
            f"{r['ceiling_qps']:.0f}, lost {r['lost']}, RSS {r['rss_mb']:.0f} MB = {r['rss_to_zone_bytes']}x"
            for r in out["runs"]
        )
    )


if __name__ == "__main__":
    main()
