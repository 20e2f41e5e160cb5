"""The node under load (docs/node-guide.md "Admission"): 50 concurrent clients, a tenth
of them hostile, against the real server (``openflame node serve``, a subprocess) on the demo
lab's map, with admission control (the defaults) and, side by side in the same run, with it
opened up (``--compare``: the limits of before: 8 at once, an unbounded queue, no decode budget,
no trim).

- idle: one client, one request at a time, rendered views of the lab (512 x 384 JPEGs): p50/p95;
- load (``--seconds``): 45 clients, each from its own loopback address (127.0.0.2...), send one
  view a second (an AR app's cadence) and honour ``Retry-After``; 5 hostile clients send, back
  to back and ignoring ``Retry-After``, decompression-friendly images under the 12 Mpx cap: the
  35 KB all-black 3464 x 3464 PNG (36 MB decoded) and an all-black 4000 x 3000 JPEG;
- the node's memory (PSS of the server and its SIFT worker processes, and the server's RSS)
  sampled every 0.2 s: idle, peak under load, and ``--recover`` seconds after the load ends.

Reports per run: answers by status (200 ok, 503 with and without Retry-After, other 5xx, 413),
the admitted good requests' p50/p95 against idle's, memory idle / peak / after. Prints one JSON
object and a final ``summary: ...`` line.
Usage: .venv/bin/python bench/node_admission_bench.py [--seconds 30] [--recover 60] [--no-compare]
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
from PIL import Image

from openflame.common.processes import free_port, stop_process
from openflame.testbed.processes import wait_healthy

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OPEN = {  # admission opened up: roughly the node of before (8 threads, an unbounded wait)
    "max_inflight": 8, "max_queued": 100_000, "queue_wait_s": 600.0, "max_per_client": 100_000,
    "max_decoded_pixels": 1_000_000_000, "trim_memory": False,
}  # fmt: skip



def tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for t in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{t}/children") as f:
                    todo += [int(x) for x in f.read().split()]
        except OSError:
            pass
    return out


def memory_mb(pid: int) -> tuple[float, float]:
    """(PSS of the process and its descendants, RSS of the process), MB."""
    pss = 0
    for p in tree(pid):
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                pss += next(int(line.split()[1]) for line in f if line.startswith("Pss:"))
        except (OSError, StopIteration):
            pass
    with open(f"/proc/{pid}/status") as f:
        rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return pss / 1024, rss / 1024


class Sampler(threading.Thread):
    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.samples, self.stop = pid, [], threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                self.samples.append((time.monotonic(), *memory_mb(self.pid)))
            except OSError:
                pass
            time.sleep(0.2)


def pct(v: list[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if v else None


def images(building: Any, room: Any) -> tuple[list[bytes], bytes, bytes]:
    from openflame.testbed import building as bld

    views = []
    for i in range(8):
        a = 2 * math.pi * i / 8
        p = np.array([room.centre[0] + 0.5 * math.cos(a), room.centre[1] + 0.5 * math.sin(a), 1.5])
        rgb = building.render(bld.camera_pose(p, 0.3 + 0.2 * math.sin(a)))
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        views.append(cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes())
    buf = io.BytesIO()
    Image.fromarray(np.zeros((3464, 3464, 3), np.uint8)).save(buf, "PNG")
    png = buf.getvalue()
    black = cv2.imencode(".jpg", np.zeros((3000, 4000, 3), np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    return views, png, black


def request_json(w: int, h: int, focal: float) -> str:
    return json.dumps({"intrinsics": {"model": "PINHOLE", "width": w, "height": h,
                                      "params": [focal, focal, w / 2, h / 2]}})  # fmt: skip


def post(c: httpx.Client, url: str, data: bytes, ctype: str, req: str) -> tuple[int, float, dict, str]:
    t0 = time.perf_counter()
    try:
        r = c.post(url + "/v1/localize", files={"image": ("q", data, ctype)}, data={"request": req}, timeout=120)
    except httpx.HTTPError as e:
        return -1, (time.perf_counter() - t0) * 1e3, {}, type(e).__name__
    ms = (time.perf_counter() - t0) * 1e3
    body = r.json() if r.headers.get("content-type", "").startswith("application/json") else {}
    return r.status_code, ms, dict(r.headers), str(body.get("status") or body.get("error") or "")


def run(label: str, map_dir: Path, extra: dict, building: Any, room: Any, args: argparse.Namespace) -> dict:
    from openflame.testbed import building as bld

    views, png, black = images(building, room)
    good_req = request_json(bld.W, bld.H, bld.FOCAL)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    cfg = Path(tempfile.mkdtemp(prefix="of-admission-")) / "node.json"
    cfg.write_text(json.dumps({"map": str(map_dir), "service_id": "bench-node", "port": port, **extra}))
    env = dict(os.environ)
    proc = subprocess.Popen([str(Path(sys.executable).parent / "openflame"), "node", "serve", "--config", str(cfg)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    try:
        try:
            wait_healthy(url + "/health", proc, 180.0, f"{label}: the node")
        except RuntimeError as e:
            if proc.poll() is None:
                proc.kill()
            err = proc.stderr.read().decode()[-2000:] if proc.stderr else ""
            raise RuntimeError(f"{e}: {err}") from None
        sampler = Sampler(proc.pid)
        sampler.start()
        # Warm-up: models, caches and every SIFT worker process (the pools start their workers as
        # work comes, and a weak query's retry has a pool of its own): a few at once, good views
        # and the black JPEG, from distinct addresses (the per-client share).
        def warm(i: int) -> None:
            with httpx.Client(transport=httpx.HTTPTransport(local_address=f"127.0.0.{200 + i}")) as c:
                for k in range(3):
                    if (i + k) % 3 == 2:
                        post(c, url, black, "image/jpeg", request_json(4000, 3000, 3500.0))
                    else:
                        post(c, url, views[(i + k) % len(views)], "image/jpeg", good_req)

        with ThreadPoolExecutor(4) as ex:
            list(ex.map(warm, range(4)))
        time.sleep(3)
        with httpx.Client() as c:
            idle_ms = []
            for i in range(args.idle):
                st, ms, _h, s = post(c, url, views[i % len(views)], "image/jpeg", good_req)
                assert st == 200 and s == "ok", (label, st, s)
                idle_ms.append(ms)
        time.sleep(3)
        mem_idle = memory_mb(proc.pid)
        t_load = time.monotonic()
        deadline = t_load + args.seconds
        results: list[dict] = []
        lock = threading.Lock()

        def good(i: int) -> None:
            addr = f"127.0.0.{i + 2}"
            with httpx.Client(transport=httpx.HTTPTransport(local_address=addr)) as c:
                k = i
                time.sleep((i % 10) / 10)  # spread the first sends over a second
                while time.monotonic() < deadline:
                    t0 = time.monotonic()
                    st, ms, h, s = post(c, url, views[k % len(views)], "image/jpeg", good_req)
                    k += 1
                    ra = h.get("retry-after")
                    with lock:
                        results.append({"who": "good", "status": st, "ms": ms, "retry_after": ra, "answer": s})
                    wait = float(ra) if st in (429, 503) and ra else max(0.0, 1.0 - (time.monotonic() - t0))
                    time.sleep(min(wait, max(0.0, deadline - time.monotonic())))

        def hostile(i: int) -> None:
            addr = f"127.0.0.{100 + i}"
            with httpx.Client(transport=httpx.HTTPTransport(local_address=addr)) as c:
                k = 0
                while time.monotonic() < deadline:
                    data, ctype, req = (png, "image/png", request_json(3464, 3464, 3000.0)) if k % 2 == 0 else (
                        black, "image/jpeg", request_json(4000, 3000, 3500.0))  # fmt: skip
                    k += 1
                    st, ms, h, s = post(c, url, data, ctype, req)
                    with lock:
                        results.append({"who": "hostile", "status": st, "ms": ms, "retry_after": h.get("retry-after"),
                                         "answer": s, "kind": ctype})  # fmt: skip

        n_hostile = args.clients // 10
        with ThreadPoolExecutor(args.clients) as ex:
            fs = [ex.submit(good, i) for i in range(args.clients - n_hostile)]
            fs += [ex.submit(hostile, i) for i in range(n_hostile)]
            for f in fs:
                f.result()
        t_end = time.monotonic()
        peak = max((s for s in sampler.samples if t_load <= s[0] <= t_end + 1), key=lambda s: s[1], default=None)
        time.sleep(args.recover)
        mem_after = memory_mb(proc.pid)
        sampler.stop.set()
        health = httpx.get(url + "/health", timeout=5).json()
    finally:
        stop_process(proc, 20.0)

    def count(pred) -> int:
        return sum(1 for r in results if pred(r))

    admitted = [r["ms"] for r in results if r["who"] == "good" and r["status"] == 200 and r["answer"] == "ok"]
    statuses: dict[str, int] = {}
    for r in results:
        statuses[f"{r['who']} {r['status']}"] = statuses.get(f"{r['who']} {r['status']}", 0) + 1
    idle_p95 = pct(idle_ms, 95)
    adm_p95 = pct(admitted, 95)
    return {
        "label": label, "settings": extra or "defaults", "admission": health.get("admission"),
        "idle_ms": {"p50": pct(idle_ms, 50), "p95": idle_p95, "n": len(idle_ms)},
        "admitted_ms": {"p50": pct(admitted, 50), "p95": adm_p95, "n": len(admitted)},
        "p95_ratio_admitted_over_idle": (adm_p95 / idle_p95) if adm_p95 and idle_p95 else None,
        "answers": statuses, "requests": len(results),
        "busy_503": count(lambda r: r["status"] == 503),
        "busy_503_without_retry_after": count(lambda r: r["status"] == 503 and not r["retry_after"]),
        "other_5xx": count(lambda r: r["status"] >= 500 and r["status"] != 503),
        "errors": count(lambda r: r["status"] < 0),
        "hostile_413": count(lambda r: r["who"] == "hostile" and r["status"] == 413),
        "memory_mb": {
            "idle_pss": mem_idle[0], "idle_rss": mem_idle[1],
            "peak_pss": peak[1] if peak else None, "peak_rss": peak[2] if peak else None,
            "after_pss": mem_after[0], "after_rss": mem_after[1], "after_s": args.recover,
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="length of the load")
    ap.add_argument("--recover", type=float, default=60.0, help="seconds after the load when memory is read again")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--idle", type=int, default=20, help="idle requests (one at a time)")
    ap.add_argument("--no-compare", action="store_true", help="only the defaults, not admission opened up")
    args = ap.parse_args()
    if args.seconds <= 0 or args.recover < 0 or args.clients < 10 or args.idle < 2:
        ap.error("--seconds > 0, --recover >= 0, --clients >= 10, --idle >= 2")

    from openflame.testbed import building as bld
    from openflame.testbed.federation import build_maps, maps_cache

    building = bld.Building(2026)
    maps = build_maps(building, maps_cache(2026), "sift", 2026)
    room = building.rooms[0]
    runs = [run("admission (defaults)", maps[room.name], {}, building, room, args)]
    if not args.no_compare:
        runs.append(run("opened up (before)", maps[room.name], OPEN, building, room, args))
    out = {"cores": len(os.sched_getaffinity(0)), "clients": args.clients, "seconds": args.seconds, "runs": runs}
    print(json.dumps(out, indent=1, default=str))
    parts = []
    for r in runs:
        m = r["memory_mb"]
        parts.append(
            f"{r['label']}: admitted p95 {r['admitted_ms']['p95'] or 0:.0f} ms = "
            f"{r['p95_ratio_admitted_over_idle'] or 0:.2f}x idle ({r['idle_ms']['p95']:.0f} ms), "
            f"{r['busy_503']} x 503 ({r['busy_503_without_retry_after']} without Retry-After), "
            f"{r['other_5xx']} other 5xx, {r['errors']} errors, PSS idle {m['idle_pss']:.0f} / peak "
            f"{m['peak_pss'] or 0:.0f} / +{m['after_s']:.0f} s {m['after_pss']:.0f} MB"
        )
    print("summary: " + "; ".join(parts))


if __name__ == "__main__":
    main()
