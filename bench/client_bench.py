"""Per-cycle time of the selector and the stitcher for 1, 5 and 20 services and windows 3, 10, 30.

One cycle: every service gets one answer; the selector scores all of them (Umeyama over the
window) and picks the best; the stitcher updates every service's map-from-VIO (robust rotation
and translation averaging over the window) and the transform from the best service to each other
one. Paper (phone): selector 1.43 ms, stitcher 0.03 ms. Prints one JSON object and a summary line.
Discovery latency and query count against local CoreDNS (cold, warm) are in federation_bench.py.
"""

from __future__ import annotations

import json
import platform
import time

import numpy as np

from openflame.client.geometry import Sim3, so3_exp
from openflame.client.selector import Selector
from openflame.client.simulator import random_rotation
from openflame.client.stitcher import Stitcher


def run(n_services: int, window: int, cycles: int = 60) -> dict[str, float]:
    rng = np.random.default_rng(0)
    frames = [Sim3(random_rotation(rng), rng.normal(size=3)) for _ in range(n_services)]
    sel = Selector(window=max(window, 3), min_frames=3)
    st = Stitcher(window=window)
    ids = [f"s{i}" for i in range(n_services)]
    D = np.eye(4)
    t_sel = t_st = 0.0
    for k in range(cycles + window):
        D = D.copy()
        D[:3, :3] = D[:3, :3] @ so3_exp(rng.normal(scale=0.05, size=3))
        D[:3, 3] += rng.normal(scale=0.5, size=3)
        answers = [X.apply_pose(D) for X in frames]
        t0 = time.perf_counter()
        for sid, C in zip(ids, answers, strict=True):
            sel.add(sid, float(k), D, C, 0.8)
        best = sel.best()
        t1 = time.perf_counter()
        for sid, C in zip(ids, answers, strict=True):
            st.add(sid, D, C)
        b = best.service_id if best else ids[0]
        for sid in ids:
            st.map_from_vio(sid)
            if sid != b:
                st.transform(b, sid)
        t2 = time.perf_counter()
        if k >= window:  # steady state: full windows
            t_sel += t1 - t0
            t_st += t2 - t1
    return {"selector_ms": 1e3 * t_sel / cycles, "stitcher_ms": 1e3 * t_st / cycles}


def main() -> None:
    rows = []
    for n in (1, 5, 20):
        for w in (3, 10, 30):
            rows.append({"services": n, "window": w, **{k: round(v, 4) for k, v in run(n, w).items()}})
    out = {"bench": "client_selector_stitcher", "machine": platform.processor() or platform.machine(), "results": rows}
    print(json.dumps(out))
    one = next(r for r in rows if r["services"] == 1 and r["window"] == 10)
    big = next(r for r in rows if r["services"] == 20 and r["window"] == 30)
    print(
        f"summary: 1 service, window 10: selector {one['selector_ms']:.3f} ms, stitcher {one['stitcher_ms']:.3f} ms "
        f"per cycle; 20 services, window 30: selector {big['selector_ms']:.2f} ms, stitcher {big['stitcher_ms']:.2f} ms"
    )


if __name__ == "__main__":
    main()
