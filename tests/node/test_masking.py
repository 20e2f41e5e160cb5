"""Semantic masking: CenterNet on real photos with people, the ultralytics YOLO decoder on
synthetic output tensors (no YOLO model file is available here), and localization in the
dynamic room with and without masking."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings, get_conf
from openflame.node.extract_features import QueryFeaturizer, load_features
from openflame.node.images import read_image
from openflame.node.localizer import Localizer
from openflame.node.masking import ObjectMasker, class_ids, load_masker, points_in_boxes
from openflame.node.masking.yolo import decode, letterbox, nms
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.pose import RigidPose

from .conftest import MODELS, SACRE, need, rotation_error_deg
from .scenes import K

CROWDS = ("02928139_3448003521.jpg", "03903474_1471484089.jpg", "60584745_2207571072.jpg")


def test_centernet_finds_people_on_sacre_coeur_and_masks_inside_boxes():
    need(MODELS / "centernet_mbv3_coco.onnx")
    conf = get_conf("sift") | {"masking": {"name": "centernet", "conf": {"classes": ["person", "backpack"]}}}
    fz = QueryFeaturizer(conf)
    for name in CROWDS:
        rgb = read_image(need(SACRE / "mapping" / name))
        kept, dropped, det = fz.local_masked(rgb)
        boxes = fz.masker.boxes(rgb, det)
        print(f"\n{name}: {len(det.boxes)} boxes {sorted(set(det.names()))}, {len(dropped)} keypoints dropped")
        assert len(det.boxes) > 0 and "person" in det.names()
        assert set(det.names()) <= {"person", "backpack"} and (det.scores >= 0.3).all()
        assert len(dropped) > 0 and points_in_boxes(dropped, boxes).all()
        assert not points_in_boxes(kept.keypoints, boxes).any()
        # Boxes lie in the lower part of these photos (people on the steps), not on the facade top.
        assert np.median(det.boxes[:, 3]) > 0.6 * rgb.shape[0]


def test_masker_configuration_errors_are_clear():
    with pytest.raises(ValueError, match="unknown class 'sofa'"):
        class_ids(["person", "sofa"])
    with pytest.raises(ValueError, match="unknown detector"):
        ObjectMasker("maskrcnn")
    with pytest.raises(FileNotFoundError, match=r"yolov8n\.onnx"):
        load_masker({"name": "yolo", "conf": {"model": "yolov8n.onnx"}})
    assert load_masker(None) is None and load_masker({"name": "none"}) is None


def _v8_tensor(objs, nc=80, n=8400, seed=0):
    """A YOLOv8-layout output [1, 4+nc, n]: the given (cx, cy, w, h, cls, score) plus low noise."""
    rng = np.random.default_rng(seed)
    a = np.zeros((4 + nc, n), np.float32)
    a[:4] = rng.uniform(0, 640, (4, n))
    a[4:] = rng.uniform(0, 0.02, (nc, n))
    col = 0
    for cx, cy, w, h, c, s in objs:
        for j in range(3):  # three overlapping candidates per object, as a real head gives
            a[:4, col] = [cx + j, cy - j, w, h]
            a[4 + c, col] = s - 0.05 * j
            col += 1
    return a[None]


def test_yolo_v8_decoder_letterbox_and_nms():
    # A 1280x720 image letterboxed into 640: scale 0.5, 140 px of padding above and below.
    img = np.zeros((720, 1280, 3), np.uint8)
    lb, r, pad = letterbox(img, 640)
    assert lb.shape == (640, 640, 3) and r == 0.5 and pad == (0, 140) and (lb[:140] == 114).all()
    objs = [(320, 320, 100, 200, 0, 0.9), (100, 300, 60, 60, 56, 0.7), (322, 318, 100, 200, 56, 0.6)]
    d = decode(_v8_tensor(objs), r, pad, (1280, 720), min_score=0.25)
    # Per class one box per object survives NMS; the chair overlapping the person is kept (class-aware).
    assert sorted(d.names()) == ["chair", "chair", "person"]
    person = d.boxes[d.classes == 0][0]
    np.testing.assert_allclose(person, [(320 - 50) * 2, (320 - 100 - 140) * 2, (320 + 50) * 2, (320 + 100 - 140) * 2])
    assert d.scores.max() == pytest.approx(0.9)


def test_yolo_v5_and_end_to_end_layouts():
    v5 = np.zeros((1, 100, 85), np.float32)
    v5[0, 0, :5] = [320, 320, 64, 128, 0.8]
    v5[0, 0, 5 + 24] = 0.9  # backpack
    d = decode(v5, 1.0, (0, 0), (640, 640), min_score=0.5)
    assert d.names() == ["backpack"] and d.scores[0] == pytest.approx(0.72)
    e2e = np.zeros((1, 300, 6), np.float32)
    e2e[0, 0] = [10, 20, 110, 220, 0.8, 66]
    d = decode(e2e, 0.5, (0, 0), (640, 640), min_score=0.5)
    assert d.names() == ["keyboard"]
    np.testing.assert_allclose(d.boxes[0], [20, 40, 220, 440])
    with pytest.raises(ValueError, match="expected an output of shape"):
        decode(np.zeros((84, 8400)), 1.0, (0, 0), (640, 640))
    assert list(
        nms(np.array([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30]], float), np.array([0.9, 0.8, 0.7]), 0.5)
    ) == [0, 2]


def _errors(loc: Localizer, views) -> tuple[list[float], list[float]]:
    t_err, r_err = [], []
    req = LocalizationRequest.model_validate({"intrinsics": K})
    for v in views:
        r = loc.localize(v.image, req)
        if r.status != "ok":
            t_err.append(math.inf)
            r_err.append(math.inf)
            continue
        p = RigidPose.from_wire(r.pose)
        t_err.append(float(np.linalg.norm(p.t - (-v.R_cw.T @ v.t_cw))))
        r_err.append(rotation_error_deg(p.R, v.R_cw.T))
    return t_err, r_err


def test_masking_in_the_dynamic_room(federation):
    masked, plain = MapBundle(federation.room_masked), MapBundle(federation.room)
    assert masked.meta.conf["masking"]["name"] == "centernet" and "masking" not in plain.meta.conf
    # The map's own features avoid the boxes the masker finds in its images.
    fz = QueryFeaturizer(masked.meta.conf)
    n_boxes = 0
    for v in federation.room_map_views:
        boxes = fz.masker.boxes(v.image)
        n_boxes += len(boxes)
        kps = (
            load_features(masked.path / "features", v.name)["keypoints"]
            if (masked.path / "features" / f"{v.name}.npz").exists()
            else np.zeros((0, 2))
        )
        assert not points_in_boxes(kps, boxes).any()
    assert n_boxes > 0
    report = {}
    for label, b in (("masked", masked), ("unmasked", plain)):
        t, r = _errors(Localizer(b, NodeSettings(place_gate=-1.0)), federation.room_queries)
        t, r = np.array(t), np.array(r)
        report[label] = {
            "localized": int(np.isfinite(t).sum()),
            "of": len(t),
            "t_mean_m": float(t[np.isfinite(t)].mean()),
            "t_p95_m": float(np.percentile(t[np.isfinite(t)], 95)),
            "r_mean_deg": float(r[np.isfinite(r)].mean()),
            "r_p95_deg": float(np.percentile(r[np.isfinite(r)], 95)),
            "t_errors_m": np.round(t, 4).tolist(),
            "map_points": b.meta.num_points3D,
        }
    m, u = report["masked"], report["unmasked"]
    report["change"] = {
        "t_mean_pct": 100 * (m["t_mean_m"] / u["t_mean_m"] - 1),
        "t_p95_pct": 100 * (m["t_p95_m"] / u["t_p95_m"] - 1),
        "r_mean_pct": 100 * (m["r_mean_deg"] / u["r_mean_deg"] - 1),
        "r_p95_pct": 100 * (m["r_p95_deg"] / u["r_p95_deg"] - 1),
    }
    print("\nmasking in the dynamic room:", json.dumps(report, indent=1))
    assert m["localized"] >= len(federation.room_queries) - 1 and u["localized"] >= len(federation.room_queries) - 1
    assert m["map_points"] < u["map_points"]  # points on the people were not mapped
