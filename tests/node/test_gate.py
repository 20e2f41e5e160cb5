"""The place gate on two maps of distinct places: own-scene queries pass, other places are
answered ``out_of_coverage`` before any local feature is computed; and the time that saves."""

from __future__ import annotations

import json
import shutil

import numpy as np

from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.gate import GATE_FILE, HEAD_FILE, GateCalibration, PlaceGate, calibrate, loo_best, train_head
from openflame.node.images import read_image
from openflame.node.localizer import Localizer
from openflame.protocol.localization import LocalizationRequest

from .helpers import queries


def rates(loc: Localizer, own: str, qs) -> dict:
    acc_own, rej_other, t_rej, names_rej = [], [], [], []
    for scene, _name, rgb, k in qs:
        r = loc.localize(rgb, LocalizationRequest.model_validate({"intrinsics": k}))
        accepted = r.status != "out_of_coverage"
        if scene == own:
            acc_own.append(accepted)
        else:
            rej_other.append(not accepted)
            if not accepted:
                assert "features" not in r.timings_ms  # rejected before any local feature
                t_rej.append(r.timings_ms["total"])
                names_rej.append((rgb, k))
    return {
        "own_accepted": float(np.mean(acc_own)),
        "other_rejected": float(np.mean(rej_other)),
        "n_own": len(acc_own),
        "n_other": len(rej_other),
        "rejected_ms_mean": float(np.mean(t_rej)) if t_rej else None,
        "_rejected": names_rej,
    }


def test_gate_calibration_is_stored_and_explained(federation):
    for path in (federation.sacre, federation.room):
        cal = GateCalibration.model_validate_json((path / GATE_FILE).read_text())
        b = MapBundle(path)
        loo = loo_best(b.globals)
        assert cal.num_images == len(b.images) and cal.loo_min == float(loo.min())
        assert cal.threshold == float(np.percentile(loo, 10) - 0.05) and cal.threshold < float(loo.min()) + 0.01


def test_gate_accepts_own_place_and_rejects_others(federation):
    qs = queries(federation)
    report = {}
    for own, path in (("sacre", federation.sacre), ("room", federation.room)):
        bundle = MapBundle(path)
        loc = Localizer(bundle, NodeSettings(estimate_focal_length=own == "sacre"))
        r = rates(loc, own, qs)
        # Time saved: the same rejected queries run through the whole pipeline with the gate off.
        ungated = Localizer(bundle, loc.settings.model_copy(update={"place_gate": -1.0}), loc.featurizer)
        full = [
            ungated.localize(rgb, LocalizationRequest.model_validate({"intrinsics": k})).timings_ms["total"]
            for rgb, k in r.pop("_rejected")
        ]
        r["ungated_ms_mean"] = float(np.mean(full)) if full else None
        r["saved_ms_per_rejected"] = (r["ungated_ms_mean"] - r["rejected_ms_mean"]) if full else None
        r["threshold"] = loc.gate_threshold()
        report[own] = r
    print("\nplace gate:", json.dumps(report, indent=1))
    for own, r in report.items():
        assert r["own_accepted"] == 1.0, (own, r)
        assert r["other_rejected"] >= 0.9, (own, r)
        assert r["saved_ms_per_rejected"] > 0


def test_projection_head_separates_neighbouring_maps(federation, tmp_path):
    """A triplet-trained head on sacre vs the room: larger margin between own and other images."""
    sacre, room = MapBundle(federation.sacre), MapBundle(federation.room)
    W, losses = train_head(sacre.globals, room.globals, dim=64, steps=200)
    assert W.shape == (sacre.globals.shape[1], 64) and losses[-1] < losses[0]
    pos_q = np.stack(
        [Localizer(sacre, NodeSettings()).featurizer.global_(read_image(p)) for p in federation.sacre_queries]
    )

    def gap(proj):
        db, own, other = proj(sacre.globals), proj(pos_q), proj(room.globals)
        return float((own @ db.T).max(1).min() - (other @ db.T).max(1).max())

    raw_gap = gap(lambda x: x)
    head_gap = gap(lambda x: PlaceGate(sacre.globals, None, W).project(x))
    print(f"\nprojection head: worst own - best other similarity, raw {raw_gap:.3f}, with head {head_gap:.3f}")
    assert head_gap > raw_gap
    # Stored with the map: the localizer picks it up, threshold re-calibrated in the projected space.
    copy = tmp_path / "sacre"
    shutil.copytree(federation.sacre, copy)
    from openflame.node.gate import fit_head_for_bundle

    cal = fit_head_for_bundle(copy, sacre.globals, room.globals, dim=64)
    assert (copy / HEAD_FILE).is_file() and cal.head and cal.head_dim == 64
    loc = Localizer(MapBundle(copy), NodeSettings())
    assert loc.gate.head is not None and loc.gate_threshold() == cal.threshold
    assert abs(cal.threshold - calibrate(PlaceGate(sacre.globals, None, loc.gate.head).db).threshold) < 1e-6
