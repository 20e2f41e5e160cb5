"""The web pages in headless Chromium (Debian's, through playwright-core: openflame.testbed.browser): the node
page's 3D viewer frame time at 100k points (and at 10k, side by side in the same browser), and the
node page's load time against a real node serving the demo lab map.

Frame time: the bench page (client-sdk/ts/web/bench) puts N synthetic points on a room's walls,
floor and ceiling in the node page's MapViewer (three.js, 1280 px wide canvas) with 20 camera
frusta, and draws ``--frames`` frames orbiting the map, each finished (a 1-pixel read waits for
the GPU), after 10 warm-up frames; and as drawn while the view moves (``interactive``: an even
sample of at most 25 000 points; the whole map is drawn when the motion stops). Headless
Chromium here has no GPU: WebGL runs on SwiftShader (on the CPU), which the JSON's ``renderer``
names; a GPU's figure is not measured here.

Load time: navigation to the node page until the map's points and waypoints are drawn
(``ready_ms``: the page's performance.now() after the first frame with the map), and until the
load event (``load_event_ms``, measured by the driver); the first in a fresh browser profile
(cold), then ``--repeats`` reloads in the same profile (warm).

Prints one JSON object and a ``summary:`` line.
Usage: .venv/bin/python bench/web_bench.py [--frames 120] [--repeats 5]
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from openflame.common.processes import free_port
from openflame.testbed import building as bld
from openflame.testbed.browser import Browser
from openflame.testbed.federation import build_maps, maps_cache
from openflame.testbed.processes import Process, cli

ROOT = Path(__file__).resolve().parents[1]

TS = ROOT / "client-sdk" / "ts"


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def viewer_frames(b: Browser, base: str, points: int, frames: int) -> dict:
    b.goto(f"{base}/viewer.html?points={points}&frames={frames}")
    return b.wait("window.__openflame?.bench", timeout=600)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    r = subprocess.run(["npm", "run", "--silent", "build"], cwd=TS, capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        sys.exit(f"npm run build failed in {TS}:\n{r.stdout[-3000:]}{r.stderr[-3000:]}")
    out: dict = {"bench": "web", "python": platform.python_version(), "frames": args.frames}

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(TS / "dist/web/bench")))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        with Browser(timeout_s=600) as b:
            out["browser"] = b.open(viewport=(1300, 1000))["browser"]
            base = f"http://127.0.0.1:{httpd.server_address[1]}"
            viewer = {}
            for n in (10_000, 100_000):
                viewer[str(n)] = viewer_frames(b, base, n, args.frames)
            out["viewer"] = viewer
            out["renderer"] = viewer["100000"]["renderer"]
            problems = b.problems()
    finally:
        httpd.shutdown()

    # The node page against a real node on the demo's lab map (built once, then cached).
    building = bld.Building(2026)
    lab = build_maps(building, maps_cache(2026), "sift", 2026)["lab"]
    work = Path(tempfile.mkdtemp(prefix="openflame-web-bench-"))
    cfg = work / "node.json"
    cfg.write_text(json.dumps({"node": {"waypoints": {"file": str(work / "waypoints.json")}}}))
    port = free_port()
    node = Process("node", [*cli("node", "serve", "--map", str(lab), "--config", str(cfg), "--port", str(port))],
                work / "node.log").start()  # fmt: skip
    try:
        node.wait_http(f"http://127.0.0.1:{port}/health", timeout=180)
        url = f"http://127.0.0.1:{port}/"
        loads = []
        with Browser(timeout_s=120) as b:
            b.open(viewport=(1280, 1000))
            for _ in range(1 + args.repeats):
                got = b.goto(url)
                st = b.wait(
                    "(() => { const s = window.__openflame?.node; return s?.ready === true && "
                    "{ errors: s.errors, ready_ms: s.ready_ms, points: s.viewer?.count ?? 0 }; })()",
                    timeout=120,
                )
                if st["errors"]:
                    sys.exit(f"the node page reported errors: {st['errors']}")
                loads.append({"load_event_ms": got["ms"], "ready_ms": round(st["ready_ms"], 1)})
                n_points = st["points"]
            for k, v in b.problems().items():
                problems[k] = problems.get(k, []) + v
    finally:
        node.stop()
    warm = loads[1:]
    keys = ("load_event_ms", "ready_ms")
    out["node_page"] = {
        "map": lab.name, "points": n_points, "cold": loads[0],
        "warm_median": {k: statistics.median(x[k] for x in warm) for k in keys} if warm else None, "runs": loads,
    }  # fmt: skip
    out["problems"] = problems
    print(json.dumps(out, indent=1))
    v100, v10 = out["viewer"]["100000"], out["viewer"]["10000"]
    wm = out["node_page"]["warm_median"] or loads[0]
    print(
        f"summary: 3D viewer at 100k points {v100['median_ms']:.1f} ms/frame median (p95 {v100['p95_ms']:.1f}; "
        f"10k: {v10['median_ms']:.1f}), {v100['interactive']['median_ms']:.1f} ms while moving "
        f"({v100['interactive']['drawn']} drawn) on {out['renderer'][:40]}; node page ({n_points} points) ready in "
        f"{loads[0]['ready_ms']:.0f} ms cold, {wm['ready_ms']:.0f} ms warm (load event {wm['load_event_ms']:.0f} ms); "
        f"{len(problems['errors'])} console errors, {len(problems['outside'])} requests off this host"
    )


if __name__ == "__main__":
    main()
