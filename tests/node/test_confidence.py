"""Pose confidence: queries sent to the right map and to wrong maps, scored by the inlier-calibrated
and the render-and-compare methods (AUROC of each); a wrong pose scores lower than a right one."""

from __future__ import annotations

import json

import numpy as np
import pycolmap

from openflame.node.bundle import MapBundle
from openflame.node.confidence import CONFIDENCE_FILE, ConfidenceCalibration, auroc
from openflame.node.config import NodeSettings
from openflame.node.localizer import INLIER_CALIBRATED, RENDER_COMPARE, Localizer
from openflame.protocol.localization import LocalizationRequest

from .helpers import queries
from .scenes import K

METHODS = (INLIER_CALIBRATED, RENDER_COMPARE)


def camera(k: dict) -> pycolmap.Camera:
    return pycolmap.Camera(model=k["model"], width=k["width"], height=k["height"], params=k["params"])


def score_all(fed):
    """For each (map, query): the two scores; a query that yields no pose scores 0 (no answer)."""
    qs = queries(fed)
    rows = []
    for own, path in (("sacre", fed.sacre), ("room", fed.room)):
        # Gate off and a low inlier floor: wrong maps then answer with (wrong) poses, the hard case.
        loc = Localizer(MapBundle(path), NodeSettings(place_gate=-1.0, min_inliers=6))
        for scene, name, rgb, k in qs:
            e, *_ = loc.estimate(rgb, camera(k), list(range(len(loc.bundle.images))), {})
            sc = loc.pose_scores(rgb, e) if e is not None else {}
            rows.append({"map": own, "query": name, "right": scene == own, "posed": e is not None} | sc)
    return rows


def test_confidence_separates_right_and_wrong_maps(federation):
    for path in (federation.sacre, federation.room):
        cal = ConfidenceCalibration.model_validate_json((path / CONFIDENCE_FILE).read_text())
        assert cal.inlier is not None and cal.render is not None and cal.num_right > 0 and cal.num_wrong > 0
    rows = score_all(federation)
    report = {"calibration": federation.calibration}
    for m in METHODS:
        pos = np.array([r.get(m, 0.0) for r in rows if r["right"]])
        neg = np.array([r.get(m, 0.0) for r in rows if not r["right"]])
        posed_neg = np.array([r.get(m, 0.0) for r in rows if not r["right"] and r["posed"]])
        report[m] = {
            "auroc": auroc(pos, neg),
            "auroc_vs_posed_wrong": auroc(pos, posed_neg),
            "right_mean": float(pos.mean()),
            "wrong_mean": float(neg.mean()),
            "n_right": len(pos),
            "n_wrong": len(neg),
            "n_wrong_posed": len(posed_neg),
        }
    print("\npose confidence:", json.dumps(report, indent=1, default=str))
    print(
        "rows:\n"
        + "\n".join(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}) for r in rows)
    )
    assert all(0.0 <= r.get(m, 0.0) <= 1.0 for r in rows for m in METHODS)
    # The calibrated values spread: not every right answer 1.00 and every wrong one 0.
    for m in METHODS:
        vals = [r[m] for r in rows if r["posed"]]
        assert sum(0.02 < v < 0.98 for v in vals) >= len(vals) / 2, (m, vals)
        assert len({round(v, 2) for v in vals if v}) >= 5, (m, vals)
    assert report[INLIER_CALIBRATED]["auroc"] >= 0.9
    assert report[RENDER_COMPARE]["auroc"] >= 0.8


def perturb(R: np.ndarray, t: np.ndarray, deg: float, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotate the camera by ``deg`` about its y axis and move its centre by ``shift`` along x."""
    a = np.radians(deg)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    R2 = Ry @ R
    c = -R.T @ t + R.T @ np.array([shift, 0.0, 0.0])
    return R2, -R2 @ c


def test_wrong_pose_scores_lower_than_right_pose(federation):
    loc = Localizer(MapBundle(federation.room), NodeSettings())
    spacing = loc.bundle.camera_spacing()
    done = render_lower = 0
    for v in federation.room_queries:
        e, *_ = loc.estimate(v.image, camera(K), list(range(len(loc.bundle.images))), {})
        if e is None:
            continue
        right = loc.pose_scores(v.image, e)
        wrong = loc.pose_scores(v.image, e, *perturb(e.R, e.t, 20.0, 2 * spacing))
        print(f"\n{v.name}: right {right}\n        wrong {wrong}")
        assert wrong[INLIER_CALIBRATED] < right[INLIER_CALIBRATED], v.name
        # The render no longer lines up with the query: its NCC drops for every wrong pose.
        assert wrong["render_ncc"] < right["render_ncc"], v.name
        render_lower += wrong[RENDER_COMPARE] < right[RENDER_COMPARE]
        done += 1
    assert done >= 6
    # Measured: 6 of 8 (6 of 7 before posed maps kept two-view tracks and one more query
    # localized). The exceptions: q07, a wrong pose whose render covers the whole query (the
    # calibrated model weighs coverage strongly), and q01 by 0.011 (0.668 vs 0.657); a known
    # limitation of render-compare, docs/node-guide.md. Inlier-calibrated and NCC: 8 of 8.
    assert render_lower >= done - 2, (render_lower, done)


def test_answer_names_the_method(federation):
    v = federation.room_queries[0]
    req = LocalizationRequest.model_validate({"intrinsics": K})
    for method, name in (("auto", RENDER_COMPARE), ("render", RENDER_COMPARE), ("inlier", INLIER_CALIBRATED)):
        r = Localizer(MapBundle(federation.room), NodeSettings(confidence_method=method)).localize(v.image, req)
        assert r.status == "ok" and r.confidence.method == name and 0 <= r.confidence.value <= 1
        assert "confidence" in r.timings_ms
