"""Federation parts of a node: the place gate's cost on out-of-coverage requests vs the full
pipeline, the confidence methods' cost, and token verification. In-process, no HTTP.

    python bench/node_federation_bench.py [--map BUNDLE] [--repeats 3]

Without ``--map`` a sacre_coeur map (``sift-gem``) is built in a temporary folder (about a
minute). Prints one JSON object, then a ``summary:`` line.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.images import read_image
from openflame.node.localizer import Localizer
from openflame.protocol.access import issue_token, verify_token
from openflame.protocol.keys import SigningKey
from openflame.protocol.localization import LocalizationRequest

SHARED = Path(__file__).resolve().parents[2] / "shared"


def req(rgb):
    h, w = rgb.shape[:2]
    k = {"model": "SIMPLE_RADIAL", "width": w, "height": h, "params": [1.2 * max(w, h), w / 2, h / 2, 0]}
    return LocalizationRequest.model_validate({"intrinsics": k})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    tmp = None
    if a.map is None:
        from openflame.node.build import build

        tmp = tempfile.TemporaryDirectory()
        a.map = build(Path(tmp.name) / "sacre", SHARED / "data" / "sacre_coeur" / "mapping", "sift-gem")
    bundle = MapBundle(a.map)
    gated = Localizer(bundle, NodeSettings(estimate_focal_length=True))
    ungated = Localizer(bundle, NodeSettings(estimate_focal_length=True, place_gate=-1.0), gated.featurizer)
    others = sorted((SHARED / "data" / "image_pair").glob("*.JPG")) + sorted(
        (SHARED / "data" / "kapture" / "berlin" / "kapture" / "sensors" / "records_data").glob("*.jpg")
    )
    imgs = [read_image(p) for p in others]
    rej, full, statuses = [], [], []
    for _ in range(a.repeats):
        for rgb in imgs:
            t = time.perf_counter()
            r = gated.localize(rgb, req(rgb))
            rej.append((time.perf_counter() - t) * 1e3)
            statuses.append(r.status)
            t = time.perf_counter()
            ungated.localize(rgb, req(rgb))
            full.append((time.perf_counter() - t) * 1e3)
    key = SigningKey.generate()
    tok = issue_token(key, "lab", issuer="https://i")
    t = time.perf_counter()
    n = 200
    for _ in range(n):
        verify_token(tok, [key.public_key], audience="lab")
    verify_us = (time.perf_counter() - t) / n * 1e6
    out = {
        "map": str(a.map),
        "out_of_coverage_queries": len(imgs),
        "rejected_fraction": statuses.count("out_of_coverage") / len(statuses),
        "gated_ms_p50": float(np.median(rej)),
        "ungated_ms_p50": float(np.median(full)),
        "saved_ms_per_rejected_p50": float(np.median(full) - np.median(rej)),
        "token_verify_us": verify_us,
        "gate_threshold": gated.gate_threshold(),
    }
    print(json.dumps(out, indent=1))
    print(
        f"summary: gate rejects {out['rejected_fraction']:.0%} of other-place queries in {out['gated_ms_p50']:.0f} ms "
        f"(full pipeline {out['ungated_ms_p50']:.0f} ms, {out['saved_ms_per_rejected_p50']:.0f} ms saved); "
        f"token check {verify_us:.0f} us"
    )
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
