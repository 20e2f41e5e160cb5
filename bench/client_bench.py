"""Per-cycle time of the selector and the stitcher, today's code against a baseline, side by side.

One cycle: every service gets one answer; the selector scores all of them and picks the best;
the stitcher updates every service's map-from-VIO and the transform from the best service to
each other one (what ``Session.step`` does). Two answer regimes: ``exact`` answers (the regime
of the earlier benchmark) and ``noisy`` ones (5 cm, 1 degree: what a real node sends; the
robust averages iterate there).

The baseline is the selector, stitcher and geometry of a git revision (default ``765c384``, the
code before the per-cycle work of docs/decisions.md), loaded from git into a throwaway package, so
both run in one process, alternating configuration by configuration: the ratio holds on a noisy machine. Times are this
process's CPU time (``time.process_time``), so other processes on the machine do not count; the
best of ``--repeats`` runs is kept.

Prints one JSON object and a ``summary:`` line. Paper (phone): selector 1.43 ms, stitcher 0.03 ms.
Usage: .venv/bin/python bench/client_bench.py [--baseline REV] [--cycles N] [--repeats R]
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from openflame.client import selector as new_selector
from openflame.client import stitcher as new_stitcher
from openflame.protocol.geometry import Sim3, so3_exp
from openflame.testbed.simulator import random_rotation

ROOT = Path(__file__).resolve().parents[1]
FILES = ("geometry", "selector", "stitcher")


def load_baseline(rev: str) -> tuple[ModuleType, ModuleType]:
    """The selector and stitcher modules of git revision ``rev``, as a throwaway package."""
    pkg = Path(tempfile.mkdtemp(prefix="openflame-bench-baseline-")) / "_baseline_client"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for f in FILES:
        src = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:client-sdk/src/openflame/client/{f}.py"],
            capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
        (pkg / f"{f}.py").write_text(src)
    sys.path.insert(0, str(pkg.parent))
    return importlib.import_module("_baseline_client.selector"), importlib.import_module("_baseline_client.stitcher")


def _answers(n: int, window: int, cycles: int, noisy: bool) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    rng = np.random.default_rng(0)
    frames = [Sim3(random_rotation(rng), rng.normal(size=3)) for _ in range(n)]
    D = np.eye(4)
    out = []
    for _ in range(cycles + window):
        D = D.copy()
        D[:3, :3] = D[:3, :3] @ so3_exp(rng.normal(scale=0.05, size=3))
        D[:3, 3] += rng.normal(scale=0.5, size=3)
        ans = []
        for X in frames:
            C = X.apply_pose(D)
            if noisy:
                C[:3, :3] = C[:3, :3] @ so3_exp(rng.normal(scale=np.radians(1.0), size=3))
                C[:3, 3] += rng.normal(scale=0.05, size=3)
            ans.append(C)
        out.append((D, ans))
    return out


def run(sel_mod: ModuleType, st_mod: ModuleType, data, n: int, window: int) -> dict[str, float]:
    sel = sel_mod.Selector(window=max(window, 3), min_frames=3)
    st = st_mod.Stitcher(window=window)
    ids = [f"s{i}" for i in range(n)]
    t_sel = t_st = 0.0
    for k, (D, answers) in enumerate(data):
        t0 = time.process_time()
        for sid, C in zip(ids, answers, strict=True):
            sel.add(sid, float(k), D, C, 0.8)
        best = sel.best()
        t1 = time.process_time()
        for sid, C in zip(ids, answers, strict=True):
            st.add(sid, D, C)
        b = best.service_id if best else ids[0]
        for sid in ids:
            st.map_from_vio(sid)
            if sid != b:
                st.transform(b, sid)
        t2 = time.process_time()
        if k >= window:  # steady state: full windows
            t_sel += t1 - t0
            t_st += t2 - t1
    cycles = len(data) - window
    return {"selector_ms": 1e3 * t_sel / cycles, "stitcher_ms": 1e3 * t_st / cycles}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default="765c384", help="git revision of the baseline code")
    ap.add_argument("--cycles", type=int, default=60, help="steady-state cycles per run")
    ap.add_argument("--repeats", type=int, default=5, help="alternating runs per configuration (best kept)")
    args = ap.parse_args()
    base = load_baseline(args.baseline)
    new = (new_selector, new_stitcher)
    rows = []
    for regime in ("exact", "noisy"):
        for n in (1, 5, 20):
            for w in (3, 10, 30):
                data = _answers(n, w, args.cycles, regime == "noisy")
                runs: dict[str, list[dict[str, float]]] = {"baseline": [], "new": []}
                for _ in range(args.repeats):
                    runs["baseline"].append(run(*base, data, n, w))
                    runs["new"].append(run(*new, data, n, w))
                row: dict = {"regime": regime, "services": n, "window": w}
                for name, rs in runs.items():
                    med = {k: float(np.min([r[k] for r in rs])) for k in rs[0]}
                    row[name] = {k: round(v, 4) for k, v in med.items()} | {
                        "total_ms": round(med["selector_ms"] + med["stitcher_ms"], 4)
                    }
                row["ratio_total"] = round(row["new"]["total_ms"] / row["baseline"]["total_ms"], 4)
                rows.append(row)
    out = {
        "bench": "client_selector_stitcher",
        "machine": platform.processor() or platform.machine(),
        "baseline": args.baseline,
        "cycles": args.cycles,
        "repeats": args.repeats,
        "results": rows,
    }
    print(json.dumps(out))

    def pick(regime: str, n: int, w: int) -> dict:
        return next(r for r in rows if r["regime"] == regime and r["services"] == n and r["window"] == w)

    parts = []
    for regime in ("exact", "noisy"):
        five, twenty = pick(regime, 5, 10), pick(regime, 20, 10)
        growth = twenty["new"]["total_ms"] / five["new"]["total_ms"]
        parts.append(
            f"{regime}: 5 services, window 10: {five['baseline']['total_ms']:.3f} -> {five['new']['total_ms']:.3f} ms "
            f"per cycle (x{five['ratio_total']:.3f}; selector {five['new']['selector_ms']:.3f}, stitcher "
            f"{five['new']['stitcher_ms']:.3f}); 20 services: {twenty['new']['total_ms']:.3f} ms ({growth:.2f}x of 5)"
        )
    print("summary: " + " | ".join(parts))


if __name__ == "__main__":
    main()
