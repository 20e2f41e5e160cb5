"""VPS node benchmark: today's hot path against the one before (the hot-path work), side by side in one run.

Builds sacre_coeur maps (sift, xfeat; cached under $OPENFLAME_CACHE_DIR/node-bench, else
$TMPDIR/openflame-node-bench), then, in one process:

- latency: every sacre_coeur image at each size through two Localizers on the same map, the
  ``baseline`` (``openflame.testbed.baselines.NODE_HOT_PATH_BEFORE``: the settings of before) and
  ``new`` (the defaults),
  alternating which goes first; p50/p95 of each stage (global descriptor, features, matching,
  pose, total) and the ratio of the p50 totals;
- throughput (xfeat, 800 px) with 1/2/4 clients sending back to back: threads sharing one
  Localizer (what the server does), and for the new pipeline also worker processes forked after
  loading (copy-on-write map and models), with their memory (PSS: shared pages counted once);
- over HTTP (``--http``, default on): the real server (uvicorn, a subprocess per pipeline)
  with 1/2/4 clients posting JPEGs, its answers' stage timings and the server process's memory;
- hloc's habit of reloading map and models per request, against keeping them loaded.

Prints one JSON object and a final ``summary: ...`` line.
Usage: .venv/bin/python bench/node_bench.py [--repeats N] [--sizes 800] [--no-http]
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from openflame.common.processes import free_port, stop_process
from openflame.testbed.processes import wait_healthy

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OPENFLAME_SHARED", ROOT.parent / "shared"))
STAGES = ("global", "features", "matching", "pose", "total")
PIPELINES = ("baseline", "new")

# Set in the parent before forking worker processes (they inherit the loaded Localizer).
_WORKER: dict[str, Any] = {}


def intrinsics(w: int, h: int) -> dict:
    return {"model": "SIMPLE_RADIAL", "width": w, "height": h, "params": [1.2 * max(w, h), w / 2, h / 2, 0.0]}


def sized(rgb: np.ndarray, side: int) -> np.ndarray:
    s = side / max(rgb.shape[:2])
    return cv2.resize(rgb, (round(rgb.shape[1] * s), round(rgb.shape[0] * s)), interpolation=cv2.INTER_AREA)


def pct(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, float)
    return {"p50": round(float(np.percentile(v, 50)), 1), "p95": round(float(np.percentile(v, 95)), 1)}


def mem_mb(pid: int | str = "self") -> dict[str, float]:
    """RSS, peak RSS and PSS (shared pages divided among their users) of a process, in MiB."""
    out: dict[str, float] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(("VmRSS:", "VmHWM:")):
            out[line.split(":")[0]] = round(int(line.split()[1]) / 1024, 1)
    rollup = Path(f"/proc/{pid}/smaps_rollup")
    if rollup.exists():
        for line in rollup.read_text().splitlines():
            if line.startswith("Pss:"):
                out["Pss"] = round(int(line.split()[1]) / 1024, 1)
    return {"rss": out.get("VmRSS", 0.0), "peak_rss": out.get("VmHWM", 0.0), "pss": out.get("Pss", 0.0)}


def cpu_s() -> float:
    """CPU seconds of this process and its live child processes (the SIFT extraction workers)."""
    total = time.process_time()
    tick = os.sysconf("SC_CLK_TCK")
    for children in Path("/proc/self/task").glob("*/children"):
        for pid in children.read_text().split():
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def _worker_localize(i: int) -> str:
    loc, imgs, request = _WORKER["loc"], _WORKER["imgs"], _WORKER["request"]
    rgb = imgs[i % len(imgs)]
    return loc.localize(rgb, request(rgb)).status


def _worker_mem(_: int) -> tuple[int, dict[str, float]]:
    time.sleep(0.2)  # let every worker take one of these tasks
    return os.getpid(), mem_mb()



def http_run(map_path: Path, overrides: dict, jpegs: list[tuple[bytes, dict]], clients_list, per_client: int) -> dict:
    """Serve ``map_path`` in a subprocess (the real server) and drive it with 1/2/4 HTTP clients."""
    import httpx

    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "node.json"
        cfg.write_text(json.dumps({"map": str(map_path), "port": port, "estimate_focal_length": True, **overrides}))
        code = (
            "import sys, uvicorn; from openflame.node.config import load_settings; "
            "from openflame.node.server import create_app; s = load_settings(sys.argv[1]); "
            "uvicorn.run(create_app(s), host=s.host, port=s.port, log_level='warning')"
        )
        proc = subprocess.Popen([sys.executable, "-c", code, str(cfg)])
        url = f"http://127.0.0.1:{port}"
        try:
            wait_healthy(url + "/health", proc, 180.0, "node server")

            def post(client: httpx.Client, k: int) -> dict:
                data, req = jpegs[k % len(jpegs)]
                r = client.post(
                    url + "/v1/localize",
                    files={"image": ("q.jpg", data, "image/jpeg"), "request": (None, json.dumps(req))},
                    timeout=120,
                )
                return r.json()

            with httpx.Client() as c:  # warm-up: first requests pay lazy initialisation
                for k in range(2):
                    post(c, k)
            loaded = mem_mb(proc.pid)
            out: dict[str, Any] = {"rps": {}, "stages_ms": {}, "ok": {}}
            for clients in clients_list:

                def client_loop(cid: int, clients: int = clients) -> list[dict]:
                    with httpx.Client() as c:
                        return [post(c, cid + clients * k) for k in range(per_client)]

                t = time.perf_counter()
                with ThreadPoolExecutor(clients) as ex:
                    answers = [a for lst in ex.map(client_loop, range(clients)) for a in lst]
                out["rps"][str(clients)] = round(len(answers) / (time.perf_counter() - t), 2)
                out["ok"][str(clients)] = f"{sum(a.get('status') == 'ok' for a in answers)}/{len(answers)}"
                stages = out["stages_ms"].setdefault(str(clients), {})
                for st in ("decode", *STAGES):
                    vals = [a["timings_ms"][st] for a in answers if st in a.get("timings_ms", {})]
                    if vals:
                        stages[st] = pct(vals)
            out["memory_mb"] = {"after_warmup": loaded, "end": mem_mb(proc.pid)}
            return out
        finally:
            stop_process(proc, 20.0)


def latency_summary(out: dict) -> str:
    parts = []
    for key, e in out["latency_ms"].items():
        b, n = e["baseline"]["total"]["p50"], e["new"]["total"]["p50"]
        parts.append(f"{key} p50 {b} -> {n} ms ({e['speedup_p50']['total']}x; CPU {e['speedup_p50']['cpu']}x)")
    return f"{', '.join(parts)} (goals: xfeat@800 >= 3x, sift@800 >= 1.5x)"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3, help="passes over the 10 query images per size")
    ap.add_argument("--sizes", default="800", help="query long sides, comma-separated")
    ap.add_argument("--confs", default="sift,xfeat")
    ap.add_argument("--clients", default="1,2,4")
    ap.add_argument("--requests-per-client", type=int, default=10)
    ap.add_argument("--throughput-confs", default="xfeat,sift")
    ap.add_argument("--gap-s", type=float, default=0.25, help="pause before each timed request (idle BLAS threads)")
    ap.add_argument("--no-http", action="store_true", help="skip the HTTP server part")
    ap.add_argument("--latency-only", action="store_true", help="skip throughput, HTTP and reload parts")
    ap.add_argument(
        "--set", action="append", default=[], metavar="FIELD=JSON", help="override a setting of the new pipeline"
    )
    args = ap.parse_args()
    from openflame.node.build import build
    from openflame.node.bundle import MapBundle
    from openflame.node.config import NodeSettings, get_conf
    from openflame.node.images import read_image
    from openflame.node.localizer import Localizer
    from openflame.protocol.localization import LocalizationRequest
    from openflame.testbed.baselines import NODE_HOT_PATH_BEFORE

    image_dir = SHARED / "data" / "sacre_coeur" / "mapping"
    names = sorted(p.name for p in image_dir.iterdir())
    cache_root = os.environ.get("OPENFLAME_CACHE_DIR") or tempfile.gettempdir()
    cache = Path(cache_root) / ("node-bench" if os.environ.get("OPENFLAME_CACHE_DIR") else "openflame-node-bench")
    overrides: dict[str, dict[str, Any]] = {"baseline": dict(NODE_HOT_PATH_BEFORE), "new": {}}
    for item in args.set:
        field, _, value = item.partition("=")
        overrides["new"][field] = json.loads(value)
    settings = {p: NodeSettings(estimate_focal_length=True, **overrides[p]) for p in PIPELINES}
    sizes = [int(s) for s in args.sizes.split(",")]
    clients_list = [int(c) for c in args.clients.split(",")]
    out: dict[str, Any] = {
        "machine": f"{os.cpu_count()} cpu, load average {os.getloadavg()[0]:.2f} at start",
        "repeats": args.repeats,
        "settings": {
            p: {k: getattr(settings[p], k) for k in {**NODE_HOT_PATH_BEFORE, **overrides["new"]}} for p in PIPELINES
        },
        "latency_ms": {},
    }

    def request(rgb: np.ndarray) -> LocalizationRequest:
        h, w = rgb.shape[:2]
        return LocalizationRequest.model_validate({"intrinsics": intrinsics(w, h)})

    queries = [read_image(image_dir / n) for n in names]
    locs: dict[str, dict[str, Localizer]] = {}
    paths: dict[str, Path] = {}
    for conf in args.confs.split(","):
        # Cached per configuration content: a changed configuration builds a new map.
        digest = hashlib.sha256(json.dumps(get_conf(conf), sort_keys=True).encode()).hexdigest()[:12]
        path = paths[conf] = cache / f"{conf}-{digest}"
        if not (path / "metadata.json").exists():
            build(path, image_dir, conf, work_dir=cache / f"{conf}-{digest}.work")
        bundle = MapBundle(path)
        locs[conf] = {p: Localizer(bundle, settings[p]) for p in PIPELINES}
        for side in sizes:
            imgs = [sized(q, side) for q in queries]
            for p in PIPELINES:  # warm-up (lazy initialisation, first-touch of the map)
                locs[conf][p].localize(imgs[0], request(imgs[0]))
            samples: dict[str, dict[str, list[float]]] = {p: {s: [] for s in (*STAGES, "cpu")} for p in PIPELINES}
            ok = dict.fromkeys(PIPELINES, 0)
            for r in range(args.repeats):
                for i, rgb in enumerate(imgs):
                    order = PIPELINES if (r + i) % 2 == 0 else PIPELINES[::-1]
                    for p in order:
                        # The baseline's idle BLAS threads spin for a while after each product:
                        # let them stop, so they do not slow the request that follows.
                        time.sleep(args.gap_s)
                        c0 = cpu_s()
                        resp = locs[conf][p].localize(rgb, request(rgb))
                        # CPU time of the process (all its threads) and its SIFT workers: robust to
                        # other jobs' load (the workers' share is counted in 10 ms clock ticks).
                        samples[p]["cpu"].append((cpu_s() - c0) * 1e3)
                        ok[p] += resp.status == "ok"
                        for s in STAGES:
                            samples[p][s].append(resp.timings_ms.get(s, 0.0))
            n = args.repeats * len(imgs)
            entry: dict[str, Any] = {p: {s: pct(v) for s, v in samples[p].items()} for p in PIPELINES}
            for p in PIPELINES:
                entry[p]["ok"] = f"{ok[p]}/{n}"
            entry["speedup_p50"] = {
                s: round(entry["baseline"][s]["p50"] / max(entry["new"][s]["p50"], 1e-3), 2)
                for s in (*STAGES, "cpu")
                if entry["baseline"][s]["p50"] > 0
            }
            out["latency_ms"][f"{conf}@{side}"] = entry

    if args.latency_only:
        print(json.dumps(out, indent=2))
        print(f"summary: {latency_summary(out)}")
        return

    # Throughput at 800 px: N clients sending back to back. Threads share one Localizer (what the
    # server does); worker processes are forked after loading, each runs whole requests, the map
    # and the models shared copy-on-write.
    imgs800 = [sized(q, 800) for q in queries]
    per = args.requests_per_client
    out["throughput_rps"], out["memory_mb"] = {}, {}
    for conf in [c for c in args.throughput_confs.split(",") if c in locs]:
        tp: dict[str, dict[str, float]] = {"baseline-threads": {}, "new-threads": {}, "new-processes": {}}
        for p in PIPELINES:
            for clients in clients_list:
                loc = locs[conf][p]
                work = [imgs800[k % len(imgs800)] for k in range(per * clients)]
                time.sleep(args.gap_s)
                t = time.perf_counter()
                with ThreadPoolExecutor(clients) as ex:
                    list(ex.map(lambda im, loc=loc: loc.localize(im, request(im)), work))
                tp[f"{p}-threads"][str(clients)] = round(len(work) / (time.perf_counter() - t), 2)
        _WORKER.update(loc=locs[conf]["new"], imgs=imgs800, request=request)
        proc_mem: dict[str, Any] = {"parent_alone_pss_mb": mem_mb()["pss"]}
        ctx = mp.get_context("fork")
        for clients in clients_list:
            pool = ctx.Pool(clients)
            try:
                pool.map(_worker_localize, range(clients), chunksize=1)  # warm-up
                t = time.perf_counter()
                pool.map(_worker_localize, range(per * clients), chunksize=1)
                tp["new-processes"][str(clients)] = round(per * clients / (time.perf_counter() - t), 2)
                mems = dict(pool.map(_worker_mem, range(clients), chunksize=1))
                # PSS counts a page shared by k processes as 1/k in each: the sum is their joint memory.
                proc_mem[f"{clients}_workers_pss_total_mb"] = round(
                    sum(m["pss"] for m in mems.values()) + mem_mb()["pss"], 1
                )
            finally:
                pool.close()  # not terminate(): SIGTERM makes glog print a stack trace per worker
                pool.join()
        for v in tp.values():
            if "1" in v and "2" in v:
                v["2_over_1"] = round(v["2"] / v["1"], 2)
        out["throughput_rps"][f"{conf}@800"] = tp
        out["memory_mb"][f"{conf}_processes_mode"] = proc_mem
    out["memory_mb"]["bench_process"] = mem_mb()

    tconf = "xfeat" if "xfeat" in locs else next(iter(locs))
    if not args.no_http:
        jpegs = []
        for rgb in imgs800:
            buf = io.BytesIO()
            from PIL import Image

            Image.fromarray(rgb).save(buf, format="JPEG", quality=92)
            h, w = rgb.shape[:2]
            jpegs.append((buf.getvalue(), {"intrinsics": intrinsics(w, h)}))
        out["http"] = {}
        for p in PIPELINES:
            out["http"][p] = http_run(paths[tconf], overrides[p], jpegs, clients_list, per)
            rps = out["http"][p]["rps"]
            if "1" in rps and "2" in rps:
                rps["2_over_1"] = round(rps["2"] / rps["1"], 2)

    # hloc's default habit: load the models and the map per request.
    ts_loaded, ts_reload = [], []
    for i in range(max(2, args.repeats)):
        rgb = imgs800[i % len(imgs800)]
        t = time.perf_counter()
        locs[tconf]["new"].localize(rgb, request(rgb))
        ts_loaded.append(time.perf_counter() - t)
        t = time.perf_counter()
        b = MapBundle(paths[tconf])
        s = settings["new"]
        Localizer(b, s).localize(rgb, request(rgb))
        ts_reload.append(time.perf_counter() - t)
    out["reload_per_request"] = {
        "loaded_ms": round(1e3 * float(np.median(ts_loaded)), 1),
        "reload_ms": round(1e3 * float(np.median(ts_reload)), 1),
        "ratio": round(float(np.median(ts_reload) / np.median(ts_loaded)), 2),
    }
    out["machine"] += f", {os.getloadavg()[0]:.2f} at end"
    print(json.dumps(out, indent=2))

    tails = []
    for key, tp in out["throughput_rps"].items():
        tails.append(
            f"{key} new threads {tp['new-threads'].get('2_over_1')}x, processes "
            f"{tp['new-processes'].get('2_over_1')}x, baseline threads {tp['baseline-threads'].get('2_over_1')}x"
        )
    tail = "2 clients / 1: " + "; ".join(tails)
    if "http" in out:
        h = out["http"]["new"]
        tail += f"; HTTP new {h['rps'].get('2_over_1')}x, node RSS {h['memory_mb']['end']['rss']} MiB"
    print(f"summary: {latency_summary(out)}; {tail} (goal >= 1.8x)")


if __name__ == "__main__":
    sys.exit(main())
