"""Real data: maps of sacre_coeur built leaving one image out; the held-out image localizes.

Each fold's map is aligned to ``reference_sfm`` with Sim(3) through the camera centres of the
images they share; the held-out pose must then be within 1 degree and 2 % of the reference's
median camera spacing, for at least 9 of 10 folds. "Spacing" is the median distance between two
reference cameras (all pairs); the error relative to the much smaller median nearest-neighbour
distance is reported too (``pos_err_nn``). Features and
matches are computed once per backend and shared by the folds (they do not depend on the fold).
"""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from openflame.node.build import build
from openflame.node.bundle import MapBundle
from openflame.node.config import NodeSettings
from openflame.node.images import read_image
from openflame.node.localizer import Localizer
from openflame.protocol.localization import LocalizationRequest
from openflame.protocol.pose import RigidPose

from .conftest import MODELS, SACRE, align_sim3, need, rotation_error_deg


def reference():
    rec = pycolmap.Reconstruction(str(need(SACRE / "reference_sfm")))
    poses = {}
    for img in rec.images.values():
        T = img.cam_from_world().inverse()
        poses[img.name] = (T.rotation.matrix(), np.asarray(T.translation))
    c = np.array([t for _, t in poses.values()])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    pairwise = float(np.median(d[np.triu_indices(len(c), 1)]))
    np.fill_diagonal(d, np.inf)
    return poses, pairwise, float(np.median(d.min(axis=1)))


def night(rgb: np.ndarray, seed: int) -> np.ndarray:
    """The photo as at dusk: 5 x darker with a gamma, bluish, with sensor noise: conditions the
    map never saw (the issue's night photo answered ok with a pose rolled 18 degrees)."""
    x = (rgb.astype(np.float32) / 255.0) ** 2.2 * 0.2 * np.array([0.7, 0.8, 1.2], np.float32)
    x += np.random.default_rng(seed).normal(0.0, 0.02, x.shape).astype(np.float32)
    return (np.clip(x, 0.0, 1.0) * 255).astype(np.uint8)


def localize_fold(conf_name, image_dir, names, held, work, i, sfm_tag=""):
    """Build the fold's map and localize the held-out photo, and its night version, with the
    node's default settings and no intrinsics (the photos have no EXIF: the node estimates the
    focal length)."""
    fold = [n for n in names if n != held]
    sfm_dir = work / f"sfm-{i}{sfm_tag}"
    out = build(work / f"map-{i}{sfm_tag}", image_dir, conf_name, names=fold, work_dir=work, sfm_dir=sfm_dir)
    bundle = MapBundle(out)
    loc = Localizer(bundle, NodeSettings())
    rgb = read_image(image_dir / held)
    req = LocalizationRequest.model_validate({})
    return bundle, loc.localize(rgb, req), loc.localize(night(rgb, i), req)


def pose_errors(bundle, ref, spacing, r, held):
    """(rotation error in degrees, position error / spacing) of an answer's pose after aligning the
    fold's map to the reference through the cameras they share."""
    shared = [m.name for m in bundle.images if m.name in ref]
    src = np.array([bundle.rec.image(m.image_id).projection_center() for m in bundle.images if m.name in ref])
    s, R, t = align_sim3(src, np.array([ref[n][1] for n in shared]))
    p = RigidPose.from_wire(r.pose)
    R_ref, t_ref = ref[held]
    return rotation_error_deg(R @ p.R, R_ref), float(np.linalg.norm(s * R @ p.t + t - t_ref)) / spacing


def run_folds(conf_name: str, work):
    ref, spacing, nn_spacing = reference()
    image_dir = need(SACRE / "mapping")
    names = sorted(p.name for p in image_dir.iterdir())
    rows = []
    for i, held in enumerate(names):
        bundle, r, dark = localize_fold(conf_name, image_dir, names, held, work, i)
        row = {"held_out": held, "status": r.status, "map_images": bundle.meta.num_images}
        row["inliers"] = r.inliers.num_inliers if r.inliers else 0
        row["confidence"] = r.confidence.value if r.confidence else None
        if r.status == "ok":
            row["rot_err_deg"], row["pos_err_rel"] = pose_errors(bundle, ref, spacing, r, held)
            row["pos_err_nn"] = row["pos_err_rel"] * spacing / nn_spacing
            row["pose"] = r.pose.model_dump()
            row["passed"] = row["rot_err_deg"] <= 1.0 and row["pos_err_rel"] <= 0.02
        else:
            row["passed"] = False
        row["night"] = {"status": dark.status, "confidence": dark.confidence.value if dark.confidence else None}
        if dark.pose is not None:
            rot, pos = pose_errors(bundle, ref, spacing, dark, held)
            row["night"] |= {"rot_err_deg": rot, "pos_err_rel": pos, "right": rot <= 5.0 and pos <= 0.1}
        rows.append(row)
    print(f"\nleave-one-out {conf_name}:\n" + "\n".join(json.dumps(r) for r in rows))
    return rows


# xfeat and xfeat-800 build the same maps; xfeat-800 extracts queries at 800 px.
@pytest.mark.parametrize("conf_name", ["sift", "xfeat", "xfeat-800"])
def test_leave_one_out_sacre_coeur(conf_name, tmp_path_factory):
    if conf_name.startswith("xfeat"):
        need(MODELS / "xfeat_backbone.onnx")
    work = tmp_path_factory.mktemp(f"loo-{conf_name}")
    rows = run_folds(conf_name, work)
    passed = sum(r["passed"] for r in rows)
    assert passed >= 9, f"{passed}/10 folds within 1 deg and 2 % of spacing: {rows}"
    # Out of conditions: a night photo is never answered ok with a wrong pose (uncertain, failed or
    # out_of_coverage are all honest answers; ok is allowed only when the pose is right).
    wrong_ok = [r["held_out"] for r in rows if r["night"]["status"] == "ok" and not r["night"]["right"]]
    assert not wrong_ok, f"night photos answered ok with a wrong pose: {wrong_ok}"
    # Reproducible: fold 0's SfM and localization rerun from scratch give the same pose (fixed seeds).
    image_dir = SACRE / "mapping"
    names = sorted(p.name for p in image_dir.iterdir())
    _, r, _ = localize_fold(conf_name, image_dir, names, names[0], work, 0, sfm_tag="-rerun")
    assert r.status == rows[0]["status"]
    if r.status == "ok":
        a, b = r.pose.position, rows[0]["pose"]["position"]
        assert np.allclose([a.x, a.y, a.z], [b["x"], b["y"], b["z"]], atol=1e-9)
