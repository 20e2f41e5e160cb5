"""VPS node benchmark: latency per backend and size, throughput vs clients, reload-per-request ratio.

Builds sacre_coeur maps (cached under $TMPDIR/openflame-node-bench), then localizes its images
in-process (no HTTP). Prints one JSON object and a final ``summary: ...`` line.
Usage: .venv/bin/python bench/node_bench.py [--repeats N]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OPENFLAME_SHARED", ROOT.parent / "shared"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=6)
    args = ap.parse_args()
    from openflame.node.build import build
    from openflame.node.bundle import MapBundle
    from openflame.node.config import NodeSettings, get_conf
    from openflame.node.extract_features import QueryFeaturizer
    from openflame.node.images import read_image
    from openflame.node.localizer import Localizer
    from openflame.protocol.localization import LocalizationRequest

    image_dir = SHARED / "data" / "sacre_coeur" / "mapping"
    names = sorted(p.name for p in image_dir.iterdir())
    cache = Path(tempfile.gettempdir()) / "openflame-node-bench"
    settings = NodeSettings(estimate_focal_length=True)
    out: dict = {"machine": f"{os.cpu_count()} cpu", "repeats": args.repeats, "latency_ms": {}}

    def request(rgb):
        h, w = rgb.shape[:2]
        k = {"model": "SIMPLE_RADIAL", "width": w, "height": h, "params": [1.2 * max(w, h), w / 2, h / 2, 0.0]}
        return LocalizationRequest.model_validate({"intrinsics": k})

    def sized(rgb, side):
        s = side / max(rgb.shape[:2])
        return cv2.resize(rgb, (round(rgb.shape[1] * s), round(rgb.shape[0] * s)), interpolation=cv2.INTER_AREA)

    queries = [read_image(image_dir / n) for n in names]
    locs = {}
    paths = {}
    for conf in ("sift", "xfeat"):
        # Cached per configuration content: a changed configuration builds a new map.
        digest = hashlib.sha256(json.dumps(get_conf(conf), sort_keys=True).encode()).hexdigest()[:12]
        path = paths[conf] = cache / f"{conf}-{digest}"
        if not (path / "metadata.json").exists():
            build(path, image_dir, conf, work_dir=cache / f"{conf}-{digest}.work")
        locs[conf] = Localizer(MapBundle(path), settings)
        for side in (640, 800, 1024):
            ts, ok = [], 0
            for i in range(args.repeats):
                rgb = sized(queries[i % len(queries)], side)
                t = time.perf_counter()
                r = locs[conf].localize(rgb, request(rgb))
                ts.append((time.perf_counter() - t) * 1e3)
                ok += r.status == "ok"
            out["latency_ms"][f"{conf}@{side}"] = {
                "p50": round(float(np.percentile(ts, 50)), 1),
                "p95": round(float(np.percentile(ts, 95)), 1),
                "ok": f"{ok}/{args.repeats}",
            }
    # Throughput: XFeat at 800 px, N clients sending back to back.
    out["throughput_rps"] = {}
    for clients in (1, 2, 4):
        imgs = [sized(queries[i % len(queries)], 800) for i in range(args.repeats * clients)]
        t = time.perf_counter()
        with ThreadPoolExecutor(clients) as ex:
            list(ex.map(lambda im: locs["xfeat"].localize(im, request(im)), imgs))
        out["throughput_rps"][str(clients)] = round(len(imgs) / (time.perf_counter() - t), 2)
    # hloc's default habit: load the models and the map per request.
    ts_loaded, ts_reload = [], []
    for i in range(max(2, args.repeats // 2)):
        rgb = sized(queries[i % len(queries)], 800)
        t = time.perf_counter()
        locs["xfeat"].localize(rgb, request(rgb))
        ts_loaded.append(time.perf_counter() - t)
        t = time.perf_counter()
        b = MapBundle(paths["xfeat"])
        Localizer(b, settings, QueryFeaturizer(b.meta.conf, query=True)).localize(rgb, request(rgb))
        ts_reload.append(time.perf_counter() - t)
    out["reload_per_request"] = {
        "loaded_ms": round(1e3 * float(np.median(ts_loaded)), 1),
        "reload_ms": round(1e3 * float(np.median(ts_reload)), 1),
        "ratio": round(float(np.median(ts_reload) / np.median(ts_loaded)), 2),
    }
    print(json.dumps(out, indent=2))
    x = out["latency_ms"]["xfeat@800"]["p50"]
    print(
        f"summary: xfeat@800 p50 {x} ms (goal < 300), sift@1024 p50 {out['latency_ms']['sift@1024']['p50']} ms, "
        f"throughput 1/2/4 clients {list(out['throughput_rps'].values())} req/s, "
        f"reload-per-request {out['reload_per_request']['ratio']}x slower"
    )


if __name__ == "__main__":
    sys.exit(main())
