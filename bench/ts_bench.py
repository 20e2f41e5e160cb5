"""The TypeScript SDK: selector + stitcher time per cycle (5 and 20 services, window 10) in Node
and in headless Chromium, side by side with the Python SDK on the same answers in the same run;
discovery time cold and warm against the demo federation's local DoH front, in Node and in the
browser; and the bundle's size, minified and gzipped: the whole bundle, and tree-shaken for an app
that only discovers (``configFromDict`` + ``createDiscoverer``) or runs a session
(client-sdk/ts/scripts/sizes.mjs, esbuild as a bundler uses the package).

``--against REV``: the same sizes and the Node per-cycle times for the SDK at commit REV (its
client-sdk/ts from ``git archive``, this checkout's node_modules), built and run in the same run on
the same machine, side by side (ratios this / REV).

Goals: per cycle for 5 services and window 10 under 1 ms (the paper's phone: 1.43 ms
selector + 0.03 ms stitcher); bundle under 60 KB gzipped.

Cold discovery: a new discoverer (empty DNS cache, no manifest seen; the HTTP connections of the
runtime may be warm); warm: the same discoverer again (answers from its TTL cache, manifests not
fetched again while their digest is unchanged). Node trusts the DoH front's self-signed certificate
through NODE_EXTRA_CA_CERTS, Chromium through its SPKI hash.

Prints one JSON object and a ``summary:`` line.
Usage: .venv/bin/python bench/ts_bench.py [--cycles N] [--repeats R] [--no-federation] [--against REV]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.client_bench import _answers, run  # noqa: E402  (the Python SDK's cycle, same definition)
from openflame.client import selector as py_selector  # noqa: E402
from openflame.client import stitcher as py_stitcher  # noqa: E402

TS = ROOT / "client-sdk" / "ts"


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def cycle_jobs(cycles: int) -> tuple[list[dict], list]:
    jobs, datas = [], []
    for n in (5, 20):
        w = 10
        data = _answers(n, w, cycles, noisy=True)
        datas.append((n, w, data))
        jobs.append(
            {
                "services": n,
                "window": w,
                "cycles": cycles,
                "frames": [
                    {"vio": D.reshape(-1).tolist(), "answers": [C.reshape(-1).tolist() for C in ans]} for D, ans in data
                ],
            }
        )
    return jobs, datas


def python_cycles(datas, repeats: int) -> list[dict]:
    out = []
    for n, w, data in datas:
        rs = [run(py_selector, py_stitcher, data, n, w) for _ in range(repeats)]
        best = min(rs, key=lambda r: r["selector_ms"] + r["stitcher_ms"])
        out.append(
            {
                "services": n,
                "window": w,
                "total_ms": round(best["selector_ms"] + best["stitcher_ms"], 4),
                "selector_ms": round(best["selector_ms"], 4),
                "stitcher_ms": round(best["stitcher_ms"], 4),
            }
        )
    return out


def federation_discovery(work: Path):
    """Start the demo federation with its DoH front; return (fed, discovery job)."""
    from openflame.testbed import building as bld
    from openflame.testbed.federation import APEX, DEMO_NODE_ENV, LocalFederation, build_maps, geo_of, maps_cache

    b = bld.Building(2026)
    maps = build_maps(b, maps_cache(2026), "sift", 2026)
    fed = LocalFederation(work / "fed", DEMO_NODE_ENV, doh=True).start()
    for room in b.rooms:
        fed.wait_published(fed.add_room(room, maps[room.name]), room)
    lat, lon = geo_of(np.array([15.0, 1.25, 0.0]))
    job = {
        "config": {
            "registries": [{"apex": APEX, "keys": fed.keyset, "discovery_url": f"{fed.registry_url}/v1/discover"}],
            "resolver": {"doh": [fed.doh_url], "timeout_s": 5.0},
        },
        "lat": lat,
        "lon": lon,
        "radius_m": 30.0,
        "repeats": 7,
        "https_only": False,
    }
    return fed, job


def sizes(sdk: Path) -> dict:
    r = subprocess.run(["node", str(TS / "scripts" / "sizes.mjs"), str(sdk)], cwd=TS, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"ts_bench: sizes of {sdk} failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout)


def base_tree(rev: str, work: Path) -> Path:
    """client-sdk/ts at ``rev``, compiled (tsc), with this checkout's (the root's) node_modules."""
    work.mkdir(parents=True, exist_ok=True)
    arch = subprocess.run(["git", "archive", rev, "client-sdk/ts"], cwd=ROOT, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(work)], input=arch.stdout, check=True)
    sdk = work / "client-sdk" / "ts"
    (sdk / "node_modules").symlink_to(ROOT / "node_modules")
    subprocess.run([str(ROOT / "node_modules" / ".bin" / "tsc"), "-p", "tsconfig.json"], cwd=sdk, check=True)
    return sdk


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=60, help="steady-state cycles per run")
    ap.add_argument("--repeats", type=int, default=7, help="runs per configuration (best kept)")
    ap.add_argument("--no-federation", action="store_true", help="skip the discovery benchmark")
    ap.add_argument("--against", metavar="REV", help="also measure the SDK at this commit, side by side")
    args = ap.parse_args()
    npm = shutil.which("npm")
    if npm is None:
        sys.exit("ts_bench: npm (Node 20) is needed")
    subprocess.run([npm, "run", "--silent", "build"], cwd=TS, check=True, stdout=subprocess.DEVNULL)
    size = json.loads((TS / "dist" / "bundle-size.json").read_text())
    size["tree_shaken"] = sizes(TS)
    jobs, datas = cycle_jobs(args.cycles)
    work = Path(tempfile.mkdtemp(prefix="openflame-ts-bench-"))
    fed = httpd = None
    against = None
    try:
        if args.against:
            base = base_tree(args.against, work / "base")
            runs = {"this": [], "base": []}
            for _ in range(3):  # alternate, so that machine load falls on both alike
                for who, cwd in (("this", TS), ("base", base)):
                    r = subprocess.run(["node", "dist/bench/node.js"], cwd=cwd, input=json.dumps({"cycles": jobs}),
                                       capture_output=True, text=True, timeout=900, check=True)  # fmt: skip
                    runs[who].append(json.loads(r.stdout)["cycles"])
            best = {w: [min((run[i] for run in rs), key=lambda x: x["total_ms"]) for i in range(len(jobs))]
                    for w, rs in runs.items()}  # fmt: skip
            against = {"rev": args.against, "sizes": sizes(base), "node_cycles": best["base"],
                       "node_cycles_this": best["this"]}  # fmt: skip
        job: dict = {"cycles": jobs}
        env = dict(os.environ)
        spki = None
        if not args.no_federation:
            fed, job["discovery"] = federation_discovery(work)
            from openflame.dns.tlscert import spki_sha256_b64

            env["NODE_EXTRA_CA_CERTS"] = str(fed.doh_cert)
            spki = spki_sha256_b64(fed.doh_cert)
        node = subprocess.run(
            ["node", "dist/bench/node.js"],
            cwd=TS,
            input=json.dumps(job),
            capture_output=True,
            text=True,
            env=env,
            timeout=900,
            check=True,
        )
        node_out = json.loads(node.stdout)
        web = work / "web"
        web.mkdir()
        shutil.copy(TS / "dist" / "bench.min.js", web)
        shutil.copy(TS / "browser" / "bench.html", web)
        (web / "job.json").write_text(json.dumps(job))
        httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(web)))
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        cmd = [
            "node",
            "scripts/browser.mjs",
            "--url",
            f"http://127.0.0.1:{httpd.server_address[1]}/bench.html",
            "--timeout",
            "600",
        ]
        if spki:
            cmd += ["--spki", spki]
        br = subprocess.run(cmd, cwd=TS, capture_output=True, text=True, timeout=900)
        br_out = json.loads(br.stdout.strip().splitlines()[-1])
        if br.returncode != 0 or "error" in br_out.get("result", {"error": 1}):
            sys.exit(f"ts_bench: browser run failed: {br.stdout[-2000:]} {br.stderr[-2000:]}")
        python = python_cycles(datas, args.repeats)
    finally:
        if httpd is not None:
            httpd.shutdown()
        if fed is not None:
            fed.stop()
        shutil.rmtree(work, ignore_errors=True)
    out = {
        "bench": "ts_sdk",
        "machine": platform.processor() or platform.machine(),
        "node": node_out["node"],
        "browser": br_out.get("browser"),
        "cycles": args.cycles,
        "regime": "noisy answers (5 cm, 1 deg), bench/client_bench.py's cycle",
        "bundle": size,
        "per_cycle": {"node": node_out["cycles"], "browser": br_out["result"]["cycles"], "python": python},
        "discovery": {"node": node_out.get("discovery"), "browser": br_out["result"].get("discovery")},
        "against": against,
        "timer": "wall clock, best of runs (Node: performance.now; Chromium: performance.now, 0.1 ms resolution "
        "without cross-origin isolation, summed over the cycles); Python: process CPU time",
    }
    print(json.dumps(out))
    five = {k: next(r for r in v if r["services"] == 5) for k, v in out["per_cycle"].items()}
    twenty = {k: next(r for r in v if r["services"] == 20) for k, v in out["per_cycle"].items()}
    f5, f20, sz = five, twenty, size
    parts = [
        f"per cycle, 5 services, window 10: Node {f5['node']['total_ms']:.3f} ms, "
        f"Chromium {f5['browser']['total_ms']:.3f} ms, Python {f5['python']['total_ms']:.3f} ms (goal < 1 ms); "
        f"20 services: Node {f20['node']['total_ms']:.3f}, Chromium {f20['browser']['total_ms']:.3f}, "
        f"Python {f20['python']['total_ms']:.3f} ms",
        f"bundle {sz['gzip_bytes'] / 1024:.1f} KB gzipped ({sz['minified_bytes'] / 1024:.1f} KB minified; "
        "goal < 60 KB)",
    ]
    for where in ("node", "browser"):
        d = out["discovery"][where]
        if d:
            parts.append(
                f"discovery {where}: cold {d['cold_ms_median']:.1f} ms, warm {d['warm_ms_median']:.1f} ms "
                f"({d['dns_queries_cold']} -> {d['dns_queries_warm']} DoH queries, {len(d['services'])} services)"
            )
    tsz = size["tree_shaken"]
    parts.append(
        f"tree-shaken: discovery only {tsz['discovery_only']['gzip_bytes'] / 1024:.1f} KB gz, "
        f"session {tsz['session']['gzip_bytes'] / 1024:.1f} KB gz"
    )
    if against:
        kb = lambda d, k: d[k]["gzip_bytes"] / 1024  # noqa: E731
        b = against["sizes"]
        a5 = [next(r for r in against[k] if r["services"] == 5) for k in ("node_cycles_this", "node_cycles")]
        parts.append(
            f"vs {against['rev']} (same run, this / then): whole {kb(tsz, 'whole'):.1f} / {kb(b, 'whole'):.1f} KB gz "
            f"({kb(tsz, 'whole') / kb(b, 'whole'):.2f}x), discovery only {kb(tsz, 'discovery_only'):.1f} / "
            f"{kb(b, 'discovery_only'):.1f} KB gz ({kb(tsz, 'discovery_only') / kb(b, 'discovery_only'):.2f}x), "
            f"Node per cycle at 5 services {a5[0]['total_ms']:.3f} / {a5[1]['total_ms']:.3f} ms "
            f"({a5[0]['total_ms'] / a5[1]['total_ms']:.2f}x)"
        )
    print("summary: " + "; ".join(parts))


if __name__ == "__main__":
    main()
