"""The CoreDNS choices behind docs/dns.md, measured side by side on one zone set:
shard length (zones of one or two geohash characters), CoreDNS's ``cache`` in front of each zone,
Go's ``GOGC`` for CoreDNS's memory, and the version-1 names (on in this version) off. Each
variant is loaded by ``dnsperf`` right after the one-record ceiling, so each ratio compares two
numbers taken seconds apart.

Run: ``.venv/bin/python bench/dns_choices.py [--services 100000]``. Prints one JSON object and a
final ``summary:`` line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import dns_bench as bb

from openflame.common.processes import free_port
from openflame.dns.coredns import CoreDnsServer, CorefileOptions, build_coredns
from openflame.dns.zones import ZonePublisher
from openflame.protocol.publication import PublishedSet


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--services", type=int, default=100_000)
    ap.add_argument("--seconds", type=int, default=8)
    args = ap.parse_args()
    binary = build_coredns()
    base = Path(tempfile.mkdtemp(prefix="openflame-dns-choices-"))
    out: dict = {"bench": "dns-choices", "services": args.services, "loadavg_start": bb.loadavg(), "variants": []}
    try:
        for chars, legacy in ((1, True), (2, True), (2, False)):
            run = bb.Run(args.services, base, False)
            run.settings = bb.settings(shard_chars=chars, legacy_names=legacy)
            run.dir = base / f"zones-{chars}-{legacy}"
            run.pub = ZonePublisher(run.dir, run.settings)
            run.pub.publish(PublishedSet(bb.APEX, 0, tuple(run.services), cursor=0))
            moved = [run.change(bb.make_service(i, run.rng, 50 + i)) for i in range(10)]
            total, files, largest = bb.zone_bytes(run.dir)
            queries = bb.query_mix(run)
            variants = [("cache off, GOGC 100", 0, "100")]
            if chars == 2 and legacy:
                variants += [("cache 1 s", 1, "100"), ("GOGC 50", 0, "50"), ("GOGC 25", 0, "25")]
            if not legacy:
                variants = [("version-1 names off, GOGC 50", 0, "50")]
            for name, cache, gogc in variants:
                with bb.Ceiling(binary, base, False, []) as top:
                    ceiling = top.measure(args.seconds)
                port = free_port()
                env = dict(os.environ, GOGC=gogc)
                opts = CorefileOptions(run.dir, run.pub.origins(), port, reload="1s", cache_seconds=cache)
                work = base / f"run-{chars}-{legacy}-{cache}-{gogc}"
                with CoreDnsServer(opts, binary=binary, workdir=work, env=env) as srv:
                    rss0 = bb.rss_kb(srv.proc.pid)
                    load = bb.dnsperf(port, queries, args.seconds, False)
                    rss = bb.rss_kb(srv.proc.pid)
                v = {
                    "shard_chars": chars,
                    "legacy_names": legacy,
                    "zones": files,
                    "variant": name,
                    "zone_bytes": total,
                    "largest_zone_bytes": largest,
                    "moved_bytes_median": sorted(m.bytes_written for m in moved)[len(moved) // 2],
                    "ceiling_qps": ceiling["qps"],
                    "qps": load["qps"],
                    "lost": load.get("lost"),
                    "ratio": round(load["qps"] / ceiling["qps"], 3),
                    "rss_mb_after_start": round(rss0 / 1024, 1),
                    "rss_mb_after_load": round(rss / 1024, 1),
                    "rss_to_zone_bytes": round(rss * 1024 / total, 2),
                }
                out["variants"].append(v)
                print(json.dumps(v), file=sys.stderr)
            shutil.rmtree(run.dir, ignore_errors=True)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    out["loadavg_end"] = bb.loadavg()
    print(json.dumps(out, indent=1))
    print(
        "summary: "
        + "; ".join(
            f"{v['zones']} zones {v['variant']}: {v['qps']:.0f} qps = {v['ratio']} of ceiling, "
            f"RSS {v['rss_mb_after_load']:.0f} MB = {v['rss_to_zone_bytes']}x, "
            f"a move rewrites {v['moved_bytes_median'] // 1000} KB"
            for v in out["variants"]
        )
    )


if __name__ == "__main__":
    main()
